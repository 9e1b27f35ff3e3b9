"""
The wire-format checks of a received VoxelGrid, before its data is read as a grid.

No ROS imports: it takes the message's fields, so it is tested directly.

Only what belongs to the message is checked here (encoding, sizes, data length); the
grid itself (voxel values, resolution, origin) is checked by
``itrs_ros.core.perception.validate_grid``, which every feature computation runs.
"""

from __future__ import annotations

import numpy as np

ENCODING = 'occupancy_u8'
MAX_VOXELS = 64 * 1024 * 1024


def grid_array(encoding: str, size: tuple[int, int, int], data: bytes) -> np.ndarray:
    """Return the occupancy array [x][y][z] of a VoxelGrid; ValueError says what is wrong."""
    if encoding != ENCODING:
        raise ValueError(f'unknown encoding {encoding!r}: only {ENCODING!r} is defined')
    sx, sy, sz = (int(v) for v in size)
    if min(sx, sy, sz) < 1:
        raise ValueError(f'grid sizes must be >= 1, got {(sx, sy, sz)}')
    expected = sx * sy * sz
    if expected > MAX_VOXELS:
        raise ValueError(f'grid of {expected} voxels exceeds the limit of {MAX_VOXELS}')
    if len(data) != expected:
        raise ValueError(f'data has {len(data)} bytes but size_x*size_y*size_z = {sx}*{sy}*{sz} '
                         f'= {expected}')
    return np.frombuffer(bytes(data), dtype=np.uint8).reshape(sx, sy, sz)
