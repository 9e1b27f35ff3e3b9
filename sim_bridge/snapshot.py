"""
Exact JSON snapshots of a world state (every box's pose and velocity).

They let a state travel between simulator processes: rebuilding from recorded poses replays
bit-identically, where replaying the action history costs a physics run per action.
Arrays go as base64 of their little-endian bytes: no float is rounded on the way.
"""

from __future__ import annotations

import base64

import numpy as np
from sim_bridge.world import StateRecord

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
