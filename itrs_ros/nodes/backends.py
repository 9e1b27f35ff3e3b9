"""
Build a Simulator backend by name.

The PyBullet trailer, a replay of a recorded oracle table, or the paper's synthetic
problem. No ROS imports.
"""

from __future__ import annotations

from typing import Sequence

from itrs_ros.core.simulator import Simulator

BACKENDS = ('trailer', 'replay', 'synthetic')


def make_backend(kind: str, *, seed: int = 0, n_boxes: int = 300,
                 actions: Sequence[str] = ('pick', 'sweep'), voxel_size: float = 0.05,
                 replay_path: str = '', trailer_depth: float = 0.0,
                 trailer: dict | None = None) -> Simulator:
    """``trailer``: more ``sim_bridge.trailer.TrailerConfig`` fields (the fallen boxes)."""
    if kind == 'trailer':
        from sim_bridge.trailer import TrailerConfig
        from sim_bridge.trailer_sim import TrailerSimulator
        return TrailerSimulator(n_boxes=n_boxes, seed=seed, actions=tuple(actions),
                                voxel_size=voxel_size,
                                config=TrailerConfig(depth=trailer_depth or None,
                                                     **(trailer or {})))
    if kind == 'replay':
        if not replay_path:
            raise ValueError('backend "replay" needs replay_path (an itrs_ros store file)')
        from itrs_ros.core.store import Store
        from sim_bridge.replay import OracleTable, ReplaySimulator
        return ReplaySimulator(OracleTable.from_store(Store(replay_path)))
    if kind == 'synthetic':
        from itrs_ros.core.synthetic import SyntheticProblem
        return SyntheticProblem(seed=seed)
    raise ValueError(f'backend must be one of {BACKENDS}, got {kind!r}')
