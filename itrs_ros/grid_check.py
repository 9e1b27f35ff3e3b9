"""Validation of a received voxel grid before anything is computed from it. No ROS
imports: it takes the message's fields, so it is tested directly."""

from __future__ import annotations

import math

import numpy as np

ENCODING = 'occupancy_u8'
MAX_VOXELS = 64 * 1024 * 1024


def grid_array(encoding: str, size: tuple[int, int, int], data: bytes, resolution: float,
               origin: tuple[float, float, float]) -> np.ndarray:
    """The occupancy array [x][y][z] of a VoxelGrid, or ValueError saying what is wrong."""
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
    if not (math.isfinite(resolution) and resolution > 0):
        raise ValueError(f'resolution must be a positive number, got {resolution}')
    if not all(math.isfinite(v) for v in origin):
        raise ValueError(f'origin must be finite, got {tuple(origin)}')
    occupancy = np.frombuffer(bytes(data), dtype=np.uint8).reshape(sx, sy, sz)
    if occupancy.max(initial=0) > 2:
        raise ValueError(f'voxel values must be FREE=0, OCCUPIED=1 or UNKNOWN=2, found '
                         f'{int(occupancy.max())}')
    return occupancy
