"""
Sensor model: the voxel occupancy grid a sensor at the robot sees of the pile.

The grid covers the trailer: x in [0, width], y in [0, depth], z in [0, height], cubic
voxels of ``resolution`` (sizes rounded up), origin (0, 0, 0), C order [x][y][z], as
``itrs_msgs/msg/VoxelGrid.msg``.

Occlusion: the sensor is modelled as orthographic along +y (the robot scans the face
from the open end): one ray per (x, z) voxel column, through the voxel centres' x and
z. The entry point of the ray into each oriented box is computed exactly (slab test);
the voxel holding the nearest entry is OCCUPIED, the voxels in front of it FREE, and
every voxel behind it UNKNOWN, so hidden space is never reported as occupied. A ray
that meets no box is FREE along its length. A box reaching in front of the grid
(y < 0) marks the ray's first voxel.
"""

from __future__ import annotations

import math

from itrs_ros.core.perception import FREE, OCCUPIED, UNKNOWN
import numpy as np
from sim_bridge.world import quat_to_matrix


def grid_shape(width: float, depth: float, height: float,
               resolution: float) -> tuple[int, int, int]:
    return tuple(int(math.ceil(v / resolution - 1e-9)) for v in (width, depth, height))


def ray_entry_depths(sizes: np.ndarray, positions: np.ndarray, orientations: np.ndarray,
                     shape: tuple[int, int, int], resolution: float,
                     origin: np.ndarray = np.zeros(3)) -> np.ndarray:
    """(sx, sz) y of the nearest box entry along each +y ray (inf where none)."""
    sx, _, sz = shape
    best = np.full(sx * sz, np.inf)
    k = sizes.shape[0]
    if k == 0:
        return best.reshape(sx, sz)
    rot = quat_to_matrix(orientations)                    # (k, 3, 3), columns = box axes
    half = sizes / 2.0
    ext = np.einsum('kij,kj->ki', np.abs(rot), half)     # AABB half extents
    res = resolution

    # Ray column ranges covered by each box's AABB (voxel centres inside it).
    def cells(axis: int, n: int) -> tuple[np.ndarray, np.ndarray]:
        lo = (positions[:, axis] - ext[:, axis] - origin[axis]) / res - 0.5
        hi = (positions[:, axis] + ext[:, axis] - origin[axis]) / res - 0.5
        return (np.clip(np.ceil(lo), 0, n).astype(np.int64),
                np.clip(np.floor(hi) + 1, 0, n).astype(np.int64))

    ix0, ix1 = cells(0, sx)
    iz0, iz1 = cells(2, sz)
    nx = np.maximum(ix1 - ix0, 0)
    nz = np.maximum(iz1 - iz0, 0)
    cnt = nx * nz
    total = int(cnt.sum())
    if total == 0:
        return best.reshape(sx, sz)
    box = np.repeat(np.arange(k), cnt)
    local = np.arange(total) - np.repeat(np.cumsum(cnt) - cnt, cnt)
    nzb = nz[box]
    ix = ix0[box] + local // nzb
    iz = iz0[box] + local % nzb
    px = origin[0] + (ix + 0.5) * res
    pz = origin[2] + (iz + 0.5) * res
    r = rot[box]                                          # (m, 3, 3)
    rel = np.stack([px - positions[box, 0], -positions[box, 1], pz - positions[box, 2]], axis=1)
    o = np.einsum('mji,mj->mi', r, rel)                   # ray origin (y = 0) in box frame
    d = r[:, 1, :]                                        # +y in box frame
    h = half[box]
    with np.errstate(divide='ignore', invalid='ignore'):
        t1 = (-h - o) / d
        t2 = (h - o) / d
    small = np.abs(d) < 1e-12
    inside = np.abs(o) <= h
    lo = np.where(small, np.where(inside, -np.inf, np.inf), np.minimum(t1, t2))
    hi = np.where(small, np.where(inside, np.inf, -np.inf), np.maximum(t1, t2))
    t_in = lo.max(axis=1)
    t_out = hi.min(axis=1)
    hit = t_in <= t_out
    flat = ix[hit] * sz + iz[hit]
    np.minimum.at(best, flat, t_in[hit])
    return best.reshape(sx, sz)


def occupancy_from_entries(entries: np.ndarray, size_y: int, resolution: float,
                           origin_y: float = 0.0) -> np.ndarray:
    """(sx, sy, sz) uint8 grid: FREE before each ray's surface, OCCUPIED at it, UNKNOWN behind."""
    sx, sz = entries.shape
    k = np.floor((entries - origin_y) / resolution)
    k = np.where(np.isfinite(k), np.clip(k, 0, None), size_y)
    k = np.where(k >= size_y, size_y, k).astype(np.int64)        # beyond the grid: unseen
    iy = np.arange(size_y)[None, :, None]
    kk = k[:, None, :]
    occ = np.where(iy < kk, FREE, np.where(iy == kk, OCCUPIED, UNKNOWN)).astype(np.uint8)
    return occ


def voxelize(sizes: np.ndarray, positions: np.ndarray, orientations: np.ndarray,
             width: float, depth: float, height: float, resolution: float
             ) -> tuple[np.ndarray, float, np.ndarray]:
    """
    Return the sensor's grid of these boxes.

    The grid is (occupancy uint8 (sx, sy, sz), resolution, origin).
    """
    if not (math.isfinite(resolution) and resolution > 0):
        raise ValueError(f'resolution must be finite and > 0, got {resolution!r}')
    origin = np.zeros(3)
    shape = grid_shape(width, depth, height, resolution)
    entries = ray_entry_depths(np.asarray(sizes, float), np.asarray(positions, float),
                               np.asarray(orientations, float), shape, resolution, origin)
    occ = occupancy_from_entries(entries, shape[1], resolution, origin[1])
    return occ, float(resolution), origin
