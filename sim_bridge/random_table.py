"""
A seeded random oracle table: the replay backend without a real table's hours of physics.

Rewards follow a hidden rule of the features (the best action
depends on two of them), so a learner has something to find. For benchmarks and tests
of the node graph; experiments use the table bench/make_standard_dataset.py records.
"""

from __future__ import annotations

import numpy as np
from sim_bridge.replay import OracleTable


def random_oracle_table(n_episodes: int = 10, length: int = 20, n_actions: int = 2, dim: int = 65,
                        seed: int = 0) -> OracleTable:
    if min(n_episodes, length, n_actions, dim) < 1 or length < 2 or dim < 2:
        raise ValueError(f'need n_episodes, n_actions >= 1, length >= 2, dim >= 2; got '
                         f'{(n_episodes, length, n_actions, dim)}')
    rng = np.random.default_rng(seed)
    n = n_episodes * length
    features = rng.random((n, dim)).astype(np.float32)
    best = (
        features[:, 0] > 0.5).astype(int) * (n_actions - 1) if n_actions > 1 else np.zeros(n, int)
    best = np.where(features[:, 1] > 0.8, (best + 1) % n_actions, best)
    means = np.full((n, n_actions), 0.3)
    means[np.arange(n), best] = 0.8
    reward = np.clip(means + rng.normal(0, 0.1, means.shape), 0, 1)
    episode = np.repeat(np.arange(n_episodes), length)
    last = np.zeros(n, bool)
    last[length - 1::length] = True
    reward[last] = np.nan
    committed = np.where(last, -1, best)
    state_ids = (np.int64(seed + 1) << 32) + np.arange(n, dtype=np.int64)
    next_ids = np.repeat(np.roll(state_ids, -1)[:, None], n_actions, axis=1)
    unloaded = np.where(np.isnan(reward), 0, np.rint(reward * 5)).astype(np.int64)
    return OracleTable(action_names=tuple(f'action_{i}' for i in range(n_actions)),
                       state_ids=state_ids,
                       features=features, episode=episode,
                       seed=np.arange(n_episodes).repeat(length),
                       committed_action=committed, reward=reward, boxes_unloaded=unloaded,
                       boxes_dropped=np.zeros((n, n_actions), np.int64),
                       damage=np.zeros((n, n_actions)),
                       next_state_id=next_ids,
                       trailer_empty=np.repeat(last[:, None], n_actions, axis=1))
