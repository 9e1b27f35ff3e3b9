"""The simulator node's parameter ranges are the ones its backend's constructor enforces."""

import pytest

from sim_bridge.trailer import N_BOXES_MAX, N_BOXES_MIN
from sim_bridge.trailer_sim import TrailerSimulator


def _ranges():
    from itrs_ros.nodes.simulator_node import PARAMS
    return {p.name: (p.low, p.high) for p in PARAMS}


def test_n_boxes_range_is_the_trailers():
    assert _ranges()['n_boxes'] == (N_BOXES_MIN, N_BOXES_MAX)


def test_voxel_size_range_is_what_the_trailer_simulator_accepts():
    low, high = _ranges()['voxel_size']
    for ok in (low, high):
        TrailerSimulator(n_boxes=N_BOXES_MIN, seed=0, voxel_size=ok).close()
    for bad in (low * 0.99, high * 1.01):
        with pytest.raises(ValueError, match='voxel_size'):
            TrailerSimulator(n_boxes=N_BOXES_MIN, seed=0, voxel_size=bad)
