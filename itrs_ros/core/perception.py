"""
Perception features from a voxel occupancy grid: the paper's map Phi (section VII).

Pure numpy: the perception node computes the features from a ``VoxelGrid`` message's
data alone, and the simulator uses the same code to place its PICK, so the pick the
features describe is the pick the simulator executes.

Frame and conventions (``itrs_msgs/msg/VoxelGrid.msg``): x across the trailer from the
left wall, y depth into the trailer from the open end where the robot stands, z up;
occupancy ``FREE=0, OCCUPIED=1, UNKNOWN=2``, C order ``[x][y][z]``; the sensor looks
along +y, so each (x, z) column of the grid is one sensor ray.

Features
--------
* ``depth_full`` (54 x 54): for each ray, the distance from the grid's front face
  (y = origin.y, the trailer's open end when origin.y = 0) to the first OCCUPIED voxel
  along +y, divided by the grid's depth extent; 1 where the ray sees nothing. UNKNOWN
  voxels are not surfaces (they are what a surface hides). Row 0 is the top (highest
  z), column 0 the smallest x; the (size_x, size_z) ray image is resampled to 54 x 54
  by nearest neighbour.
* ``depth`` (8 x 8): block means of ``depth_full`` over near-equal blocks (6 or 7 px).
* The heuristic pick point (:func:`pick_location`): the robot's front is the nearest
  surface; the front layer is the surfaces within ``layer_tolerance`` of the nearest
  surface above ``floor_band`` (so fallen boxes on the floor do not hide the wall),
  limited to ``reach`` beyond the robot's front. The default pick takes the highest
  exposed surface of that layer (the top of a column); the plunger's top edge is
  aligned with it, its centre sits on the run of top cells nearest the trailer's
  centre line, and its face on that run's nearest surface (y). ``target_z`` picks the
  front-layer surface nearest that height instead.
* ``ehcpbu``: the non-FREE voxel volume (OCCUPIED, or UNKNOWN behind a surface: a
  face implies a box body behind it) inside the plunger prism - footprint
  ``plunger_width`` x ``plunger_height`` centred on the pick point, from the pick
  surface ``grab_depth`` deep along +y - divided by ``box_volume``; 0 when there is
  no valid pick (an empty trailer).
* ``occupied_fraction``: the fraction of voxels that are OCCUPIED.

``feature_vector`` is x = Phi(v): the 8 x 8 depth map row-major, then EHCPBU
(``FEATURE_DIM = 65`` float32 values). ``x[MIRROR]`` is the feature vector of the scene
mirrored left to right (x -> width - x): each depth row reversed, EHCPBU kept;
``DEPTH_ROWS`` are the index sets of the depth map's rows.
"""

from __future__ import annotations

from dataclasses import dataclass
import math
from typing import Sequence

import numpy as np

FREE = 0
OCCUPIED = 1
UNKNOWN = 2

DEPTH_FULL_SIZE = 54
DEPTH_SIZE = 8
FEATURE_DIM = DEPTH_SIZE * DEPTH_SIZE + 1
MIRROR = np.r_[np.arange(DEPTH_SIZE * DEPTH_SIZE).reshape(DEPTH_SIZE, DEPTH_SIZE)[:, ::-1].ravel(),
               DEPTH_SIZE * DEPTH_SIZE]
# The depth map's rows, each one height of the wall, as index sets of x.
DEPTH_ROWS = tuple(np.arange(r * DEPTH_SIZE, (r + 1) * DEPTH_SIZE) for r in range(DEPTH_SIZE))

# Plunger and heuristic defaults, shared with the simulator's PICK (sim_bridge.actions).
PLUNGER_WIDTH = 0.8        # m, along x (an array of suction cups spanning 1-3 boxes)
PLUNGER_HEIGHT = 0.5       # m, along z
GRAB_DEPTH = 0.4           # m, depth of the EHCPBU prism behind the pick surface
BOX_VOLUME = 0.07          # m^3, the normalised box volume (mean of the trailer's types)
LAYER_TOLERANCE = 0.25     # m, surfaces this close behind the front count as front layer
FLOOR_BAND = 0.45          # m, surfaces below this height may be fallen boxes
REACH = 1.6                # m, how far beyond the robot's front the arm can pick


@dataclass(frozen=True)
class PickLocation:
    """The plunger's target: centre of its face on the pile, in the grid's frame [m]."""

    point: np.ndarray      # (3,) x, y (the pick surface), z
    valid: bool


@dataclass(frozen=True)
class PerceptionFeatures:
    """Features of one observation (see the module docstring)."""

    depth_full: np.ndarray     # (54, 54) float32 in [0, 1]
    depth: np.ndarray          # (8, 8) float32 in [0, 1]
    ehcpbu: float
    pick_point: np.ndarray     # (3,) float64
    pick_valid: bool
    occupied_fraction: float


def validate_grid(occupancy, resolution: float, origin: Sequence[float],
                  shape: Sequence[int] | None = None) -> tuple[np.ndarray, float, np.ndarray]:
    """
    Check a grid and return it as (uint8 (sx, sy, sz) array, resolution, origin (3,)).

    ``occupancy`` is a 3-D array, or flat data (a VoxelGrid message's ``data``) with
    ``shape`` = (size_x, size_y, size_z). Raises ``ValueError`` naming what is wrong.
    """
    try:
        res = float(resolution)
    except (TypeError, ValueError):
        raise ValueError(f'resolution must be a number, got {resolution!r}') from None
    if not math.isfinite(res) or res <= 0.0:
        raise ValueError(f'resolution must be finite and > 0, got {resolution!r}')
    org = np.asarray(origin, dtype=np.float64).reshape(-1)
    if org.shape != (3,) or not np.all(np.isfinite(org)):
        raise ValueError(f'origin must be 3 finite numbers, got {origin!r}')
    if isinstance(occupancy, (bytes, bytearray, memoryview)):
        arr = np.frombuffer(occupancy, dtype=np.uint8)
    else:
        arr = np.asarray(occupancy)
    if arr.dtype == np.bool_:
        arr = arr.astype(np.uint8)
    if not np.issubdtype(arr.dtype, np.integer):
        raise ValueError('occupancy must hold integers FREE/OCCUPIED/UNKNOWN, '
                         f'got dtype {arr.dtype}')
    if shape is not None:
        dims = tuple(int(s) for s in shape)
        if len(dims) != 3 or min(dims) < 1:
            raise ValueError(f'shape must be 3 sizes >= 1, got {tuple(shape)!r}')
        if arr.size != dims[0] * dims[1] * dims[2]:
            raise ValueError(f'occupancy has {arr.size} values but shape {dims} needs '
                             f'{dims[0] * dims[1] * dims[2]}')
        arr = arr.reshape(dims)
    if arr.ndim != 3 or min(arr.shape) < 1:
        raise ValueError(f'occupancy must be a 3-D grid (sx, sy, sz) with sizes >= 1, '
                         f'got shape {arr.shape}')
    if arr.size and (arr.min() < FREE or arr.max() > UNKNOWN):
        bad = arr[(arr < FREE) | (arr > UNKNOWN)].reshape(-1)[0]
        raise ValueError(f'occupancy values must be 0 (FREE), 1 (OCCUPIED) or 2 (UNKNOWN), '
                         f'found {int(bad)}')
    return arr.astype(np.uint8, copy=False), res, org


def first_surface(occupancy: np.ndarray) -> np.ndarray:
    """Index along y of the first OCCUPIED voxel of each (x, z) ray; size_y if none."""
    occ = occupancy == OCCUPIED
    hit = occ.any(axis=1)
    first = np.argmax(occ, axis=1)
    return np.where(hit, first, occupancy.shape[1]).astype(np.int64)


def depth_image(first: np.ndarray, size_y: int, size: int = DEPTH_FULL_SIZE) -> np.ndarray:
    """(size, size) normalised depth map from the (sx, sz) first-surface indices."""
    sx, sz = first.shape
    cols = np.minimum(((np.arange(size) + 0.5) * sx / size).astype(np.int64), sx - 1)
    rows = np.minimum(((np.arange(size) + 0.5) * sz / size).astype(np.int64), sz - 1)
    rows = sz - 1 - rows            # row 0 is the top of the trailer
    return (first[np.ix_(cols, rows)].T / float(size_y)).astype(np.float32)


def downsample(image: np.ndarray, size: int = DEPTH_SIZE) -> np.ndarray:
    """Block means of a 2-D image over ``size`` x ``size`` near-equal blocks."""
    h, w = image.shape
    re = np.round(np.linspace(0, h, size + 1)).astype(np.int64)
    ce = np.round(np.linspace(0, w, size + 1)).astype(np.int64)
    sums = np.add.reduceat(np.add.reduceat(image.astype(np.float64), re[:-1], axis=0),
                           ce[:-1], axis=1)
    counts = np.outer(np.diff(re), np.diff(ce))
    return (sums / counts).astype(np.float32)


def pick_location(occupancy: np.ndarray, resolution: float, origin: Sequence[float],
                  target_z: float | None = None, *,
                  plunger_width: float = PLUNGER_WIDTH, plunger_height: float = PLUNGER_HEIGHT,
                  layer_tolerance: float = LAYER_TOLERANCE, floor_band: float = FLOOR_BAND,
                  reach: float = REACH, first: np.ndarray | None = None) -> PickLocation:
    """Find the heuristic pick location on a validated grid (see the module docstring)."""
    org = np.asarray(origin, dtype=np.float64)
    if first is None:
        first = first_surface(occupancy)
    sx, sy, sz = occupancy.shape
    seen = first < sy
    if not seen.any():
        return PickLocation(point=np.zeros(3), valid=False)
    res = float(resolution)
    z_centre = org[2] + (np.arange(sz) + 0.5) * res
    near = first[seen].min()
    upper = seen & (z_centre[None, :] >= org[2] + floor_band)
    front = first[upper].min() if upper.any() else near
    limit = min(front + int(round(layer_tolerance / res)), near + int(round(reach / res)))
    cand = seen & (first <= limit)
    ixs, izs = np.nonzero(cand)
    x_mid = sx / 2.0
    if target_z is None:
        iz = izs.max()
        row = np.nonzero(cand[:, iz])[0]
        z_c = org[2] + (iz + 1) * res - plunger_height / 2.0   # top edge on the box top
    else:
        dz = np.abs(z_centre[izs] - float(target_z))
        iz = izs[dz == dz.min()].max()
        row = np.nonzero(cand[:, iz])[0]
        z_c = float(target_z)
    # Split the row's candidate cells into contiguous runs; take the run nearest mid-x.
    breaks = np.nonzero(np.diff(row) > 1)[0]
    runs = np.split(row, breaks + 1)
    centres = np.array([(r[0] + r[-1] + 1) / 2.0 for r in runs])
    best = runs[int(np.argmin(np.abs(centres - x_mid)))]
    x_c = org[0] + (best[0] + best[-1] + 1) / 2.0 * res
    x_lo, x_hi = org[0] + plunger_width / 2.0, org[0] + sx * res - plunger_width / 2.0
    x_c = min(max(x_c, x_lo), x_hi) if x_lo <= x_hi else org[0] + sx * res / 2.0
    z_lo, z_hi = org[2] + plunger_height / 2.0, org[2] + sz * res - plunger_height / 2.0
    z_c = min(max(z_c, z_lo), z_hi) if z_lo <= z_hi else org[2] + sz * res / 2.0
    # The plunger goes onto the chosen surface (the nearest point of its run), so the
    # box it aims at is reached even when a lower box stands out in front of it.
    iy = int(first[best, iz].min())
    return PickLocation(point=np.array([x_c, org[1] + iy * res, z_c]), valid=True)


def _cells(o: float, res: float, n: int, centre: float, width: float) -> slice:
    """Voxel indices whose centres lie inside [centre - width/2, centre + width/2]."""
    lo = int(math.ceil((centre - width / 2.0 - o) / res - 0.5 - 1e-9))
    hi = int(math.floor((centre + width / 2.0 - o) / res - 0.5 + 1e-9))
    return slice(max(lo, 0), max(min(hi + 1, n), 0))


def ehcpbu_at(occupancy: np.ndarray, resolution: float, origin: Sequence[float],
              pick: PickLocation, *, plunger_width: float = PLUNGER_WIDTH,
              plunger_height: float = PLUNGER_HEIGHT, grab_depth: float = GRAB_DEPTH,
              box_volume: float = BOX_VOLUME) -> float:
    """Estimated boxes a PICK at ``pick`` unloads: non-FREE volume in its prism / box volume."""
    if not pick.valid:
        return 0.0
    org = np.asarray(origin, dtype=np.float64)
    res = float(resolution)
    sx, sy, sz = occupancy.shape
    fx = _cells(org[0], res, sx, pick.point[0], plunger_width)
    fz = _cells(org[2], res, sz, pick.point[2], plunger_height)
    fy = _cells(org[1], res, sy, pick.point[1] + grab_depth / 2.0, grab_depth)
    block = occupancy[fx, fy, fz]
    return float(np.count_nonzero(block != FREE)) * res ** 3 / box_volume


def features_from_grid(occupancy, resolution: float, origin: Sequence[float],
                       shape: Sequence[int] | None = None, *,
                       plunger_width: float = PLUNGER_WIDTH,
                       plunger_height: float = PLUNGER_HEIGHT,
                       grab_depth: float = GRAB_DEPTH, box_volume: float = BOX_VOLUME
                       ) -> PerceptionFeatures:
    """Phi(v): depth maps, EHCPBU and pick point of one grid (ValueError on a bad grid)."""
    occ, res, org = validate_grid(occupancy, resolution, origin, shape)
    for name, value in (('plunger_width', plunger_width), ('plunger_height', plunger_height),
                        ('grab_depth', grab_depth), ('box_volume', box_volume)):
        if not (isinstance(value, (int, float)) and math.isfinite(value) and value > 0):
            raise ValueError(f'{name} must be finite and > 0, got {value!r}')
    first = first_surface(occ)
    full = depth_image(first, occ.shape[1])
    pick = pick_location(occ, res, org, plunger_width=plunger_width,
                         plunger_height=plunger_height, first=first)
    e = ehcpbu_at(occ, res, org, pick, plunger_width=plunger_width,
                  plunger_height=plunger_height, grab_depth=grab_depth, box_volume=box_volume)
    return PerceptionFeatures(depth_full=full, depth=downsample(full), ehcpbu=e,
                              pick_point=pick.point, pick_valid=pick.valid,
                              occupied_fraction=(float(np.count_nonzero(occ == OCCUPIED))
                                                 / occ.size))


def feature_vector(features: PerceptionFeatures) -> np.ndarray:
    """Compute x = Phi(v): the 8 x 8 depth map row-major, then EHCPBU (FEATURE_DIM float32)."""
    return np.concatenate([np.asarray(features.depth, dtype=np.float32).reshape(-1),
                           np.array([features.ehcpbu], dtype=np.float32)])
