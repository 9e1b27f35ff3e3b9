"""
Exact JSON snapshots of a world state (every box's pose and velocity).

They let a state travel between simulator processes: rebuilding from recorded poses replays
bit-identically, where replaying the action history costs a physics run per action.
Arrays go as base64 of their little-endian bytes: no float is rounded on the way.
"""

from __future__ import annotations

import base64

import numpy as np
from sim_bridge.trailer import Trailer
from sim_bridge.world import StateRecord

# A snapshot from another process is checked before it is stored: one whose poses
# PyBullet would take as they are (NaN, a box a kilometre away, a zero quaternion) gave
# an outcome with success, and a box id the trailer has not failed only at the next run,
# with the bad state kept under its id for every later request.
POSE_MARGIN = 0.5          # m a box centre may lie beyond the trailer's walls, floor, roof
SPEED_MAX = 50.0           # m/s and rad/s
QUATERNION_TOLERANCE = 1e-3

_FIELDS = {'ids': '<i8', 'positions': '<f8', 'orientations': '<f8', 'linear': '<f8',
           'angular': '<f8'}
_WIDTH = {'ids': 0, 'positions': 3, 'orientations': 4, 'linear': 3, 'angular': 3}


def record_to_json(rec: StateRecord) -> dict:
    return {name: base64.b64encode(np.ascontiguousarray(getattr(rec, name),
                                                        dtype=dt).tobytes()).decode('ascii')
            for name, dt in _FIELDS.items()}


def record_from_json(d: dict) -> StateRecord:
    try:
        arrays = {name: np.frombuffer(base64.b64decode(d[name]),
                                      dtype=dt).copy() for name, dt in _FIELDS.items()}
    except (KeyError, TypeError, ValueError) as e:
        raise ValueError(f'state snapshot is missing or has a bad field: {e}') from None
    k = arrays['ids'].size
    for name, width in _WIDTH.items():
        if width:
            if arrays[name].size != k * width:
                raise ValueError(f'state snapshot field {name} has {arrays[name].size} values, '
                                 f'expected {k} boxes x {width}')
            arrays[name] = arrays[name].reshape(k, width)
    return StateRecord(ids=arrays['ids'].astype(np.int64), positions=arrays['positions'],
                       orientations=arrays['orientations'], linear=arrays['linear'],
                       angular=arrays['angular'])


def check_record(rec: StateRecord, trailer: Trailer) -> None:
    """Raise ValueError, saying what is wrong, unless ``rec`` can be a state of ``trailer``."""
    ids = rec.ids
    if ids.size and (int(ids.min()) < 0 or int(ids.max()) >= trailer.n_boxes):
        raise ValueError(f'state snapshot names box ids outside 0..{trailer.n_boxes - 1}, '
                         "the trailer's boxes")
    if np.unique(ids).size != ids.size:
        raise ValueError('state snapshot names a box twice')
    for name in ('positions', 'orientations', 'linear', 'angular'):
        if not np.isfinite(getattr(rec, name)).all():
            raise ValueError(f'state snapshot field {name} holds a value that is not finite')
    norms = np.linalg.norm(rec.orientations, axis=1)
    if np.any(np.abs(norms - 1.0) > QUATERNION_TOLERANCE):
        k = int(np.argmax(np.abs(norms - 1.0)))
        raise ValueError(f'state snapshot orientation of box {int(ids[k])} is no unit '
                         f'quaternion (norm {norms[k]:.6g})')
    cfg = trailer.config
    lo = np.full(3, -POSE_MARGIN)
    hi = np.array([cfg.width, trailer.depth, cfg.height]) + POSE_MARGIN
    outside = ~((rec.positions >= lo) & (rec.positions <= hi)).all(axis=1)
    if outside.any():
        k = int(np.flatnonzero(outside)[0])
        raise ValueError(f'state snapshot puts box {int(ids[k])} at '
                         f'{np.round(rec.positions[k], 3).tolist()}, outside the trailer '
                         f'(x 0..{cfg.width:g}, y 0..{trailer.depth:g}, z 0..{cfg.height:g} m, '
                         f'{POSE_MARGIN:g} m margin)')
    fast = np.maximum(np.abs(rec.linear).max(axis=1, initial=0.0),
                      np.abs(rec.angular).max(axis=1, initial=0.0)) > SPEED_MAX
    if fast.any():
        k = int(np.flatnonzero(fast)[0])
        raise ValueError(f'state snapshot gives box {int(ids[k])} a speed over {SPEED_MAX:g}')
