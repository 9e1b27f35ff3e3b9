"""
What the visual topics show, as plain arrays (no ROS): tested without a graph.

Everything is in the grid's frame (``trailer`` by default, see ``VoxelGrid.msg``):
x across the trailer from its left wall, y into the trailer from the open end where
the robot stands, z up; metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

from itrs_ros.core import perception
import numpy as np

# RGBA colours of the shapes, one per role, so a viewer reads them at a glance.
PICK_COLOUR = (0.1, 0.8, 0.2, 0.6)
SWEEP_COLOUR = (0.1, 0.4, 1.0, 0.5)
PRISM_COLOUR = (1.0, 0.6, 0.0, 0.35)
TEXT_COLOUR = (1.0, 1.0, 1.0, 1.0)
BOX_COLOUR = (0.72, 0.53, 0.32, 1.0)      # cardboard
FOOTPRINT_THICKNESS = 0.02     # m: the plunger face drawn as a thin plate
SWEEP_ZONE_HEIGHT = 0.02       # m: the rollers act on boxes touching the floor
DEFAULT_TRAILER_WIDTH = 2.5    # m: width of the sweep zone when the caller knows no better


@dataclass(frozen=True)
class Shape:
    """One marker's geometry: an axis-aligned box, a sphere, or a text label."""

    kind: str                       # 'cube', 'sphere' or 'text'
    centre: tuple[float, float, float]
    size: tuple[float, float, float]
    colour: tuple[float, float, float, float]
    text: str = ''
    orientation: tuple[float, float, float, float] = (0.0, 0.0, 0.0, 1.0)   # x, y, z, w
    shape_id: int = -1              # a stable marker id (a box's id); -1: by position


def box_shapes(ids: np.ndarray, positions: np.ndarray, orientations: np.ndarray,
               sizes: np.ndarray) -> list[Shape]:
    """Return one oriented cube per box still in the trailer, its marker id the box id."""
    return [Shape('cube', tuple(float(v) for v in positions[k]), tuple(float(v) for v in sizes[k]),
                  BOX_COLOUR, orientation=tuple(float(v) for v in orientations[k]),
                  shape_id=int(ids[k]))
            for k in range(len(ids))]


def occupied_points(occupancy: np.ndarray, resolution: float,
                    origin: Sequence[float]) -> np.ndarray:
    """
    Return the centres of the OCCUPIED voxels as an (N, 3) float32 array.

    The order is the grid's C order ([x][y][z]), so the points of one grid are always
    the same bytes.
    """
    occ = np.asarray(occupancy)
    if occ.ndim != 3:
        raise ValueError(f'occupancy must be a 3-D grid, got shape {occ.shape}')
    idx = np.argwhere(occ == perception.OCCUPIED)
    org = np.asarray(origin, dtype=np.float64).reshape(3)
    return ((idx + 0.5) * float(resolution) + org).astype(np.float32)


def depth_pixels(depth: Sequence[float], rows: int, cols: int) -> np.ndarray:
    """Return a Features depth map as a (rows, cols) float32 image, row 0 at the top."""
    values = np.asarray(depth, dtype=np.float32)
    if rows < 1 or cols < 1 or values.size != rows * cols:
        raise ValueError(f'depth has {values.size} values, not {rows} x {cols}')
    return values.reshape(rows, cols)


def ehcpbu_prism(pick_point: Sequence[float], *, plunger_width: float = perception.PLUNGER_WIDTH,
                 plunger_height: float = perception.PLUNGER_HEIGHT,
                 grab_depth: float = perception.GRAB_DEPTH) -> Shape:
    """Return the prism whose non-free volume EHCPBU measures, behind the pick surface."""
    x, y, z = (float(v) for v in pick_point)
    return Shape('cube', (x, y + grab_depth / 2.0, z), (plunger_width, grab_depth, plunger_height),
                 PRISM_COLOUR)


def action_shapes(action_name: str, leaf: int, pick_point: Sequence[float], pick_valid: bool, *,
                  trailer_width: float = DEFAULT_TRAILER_WIDTH) -> list[Shape]:
    """
    Return what a decision looks like: where the robot acts, and a label.

    PICK (``pick``, ``pick@Z``): the pick point and the plunger footprint on the pick
    surface; the plunger's height for ``pick@Z`` is set by the simulator from the
    grid, so the footprint is drawn at the perception's pick point either way. SWEEP
    (``sweep``, ``sweep@D``): the floor strip the rollers reach, from the front layer
    (the pick surface's depth) D m into the trailer. Any other action name (the
    synthetic problem's) gets the label only.
    """
    from sim_bridge.actions import parse_action   # the action names' one parser

    x, y, z = (float(v) for v in pick_point)
    shapes: list[Shape] = []
    try:
        spec = parse_action(action_name)
    except ValueError:
        spec = None
    top = z + perception.PLUNGER_HEIGHT / 2.0
    if spec is not None and spec.kind == 'pick' and pick_valid:
        shapes.append(Shape('sphere', (x, y, z), (0.08, 0.08, 0.08), PICK_COLOUR))
        footprint = (perception.PLUNGER_WIDTH, FOOTPRINT_THICKNESS, perception.PLUNGER_HEIGHT)
        shapes.append(Shape('cube', (x, y - FOOTPRINT_THICKNESS / 2.0, z), footprint,
                            PICK_COLOUR))
    elif spec is not None and spec.kind == 'sweep':
        front = y if pick_valid else 0.0
        centre = (trailer_width / 2.0, front + spec.reach / 2.0, SWEEP_ZONE_HEIGHT / 2.0)
        shapes.append(Shape('cube', centre, (trailer_width, spec.reach, SWEEP_ZONE_HEIGHT),
                            SWEEP_COLOUR))
        top = 0.5
    shapes.append(Shape('text', (x, y - 0.3, top + 0.3), (0.0, 0.0, 0.2), TEXT_COLOUR,
                        f'{action_name} (leaf {int(leaf)})'))
    return shapes
