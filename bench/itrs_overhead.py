"""
Overhead of one ITRS iteration without the simulator's cost.

A store is pre-filled with ``--tuples`` outcomes over continuous 65-wide features
(8x8 depth map + EHCPBU, the perception layout) and 3 actions, then the real
:class:`itrs_ros.core.itrs.Trainer` runs ITRS iterations on an instant simulator. Each
iteration does: observe, encode, leaf lookup, SelectActions, the (instant) simulator
calls, the durable store writes, and the tree retrain on the whole dataset
(RemainingLeaves included). The encoder is fitted once and kept (its retraining is
timed separately below), as the paper's retraining runs beside the simulator anyway.

Target (issue #3): median iteration <= 0.5 s at 2000 tuples, m = 16.

    .venv/bin/python -m bench.itrs_overhead [--tuples 2000] [--m 16] [--max-depth 3]
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import tempfile
import time

from itrs_ros.core import bandits
from itrs_ros.core.encoder import EncoderBinariser
from itrs_ros.core.itrs import ITRSConfig, Trainer
from itrs_ros.core.simulator import Outcome
from itrs_ros.core.store import Store
import numpy as np

N_ACTIONS = 3


def features(stream: int, k: int) -> np.ndarray:
    rng = np.random.default_rng([stream, k])
    return np.r_[rng.random(64), rng.gamma(2.0, 2.0)]


def rewards(x: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    mu = np.array([np.clip(x[64] / 8.0, 0, 1), x[56:64].mean(), 0.5 * x[:8].mean()])
    return np.clip(mu + rng.normal(0, 0.1, 3), 0, 1)


class InstantWorld:
    """A Simulator with no cost: continuous features, 3 actions, no dynamics."""

    action_names = ('pick', 'sweep', 'pick_low')

    def __init__(self) -> None:
        self._stream, self._k = 0, 0
        self.sim_seconds = 0.0

    @property
    def state_id(self) -> int:
        return 10_000_000 + self._stream * 100_000 + self._k

    @property
    def done(self) -> bool:
        return False

    def reset(self, seed: int) -> int:
        self._stream, self._k = seed % 97, 0
        return self.state_id

    def observe(self) -> np.ndarray:
        return features(self._stream, self._k)

    def simulate(self, state_id: int, action: int, commit: bool = False) -> Outcome:
        t0 = time.perf_counter()
        x = features(self._stream, self._k)
        r = float(rewards(x, np.random.default_rng([state_id, action]))[action])
        if commit:
            self._k += 1
        self.sim_seconds += time.perf_counter() - t0
        return Outcome(state_id=state_id, action=action, reward=r,
                       next_state_id=self.state_id, committed=commit)


def prefill(store: Store, tuples: int, seed: int) -> None:
    rng = np.random.default_rng(seed)
    written, k = 0, 0
    while written < tuples:
        x = features(1000 + seed, k)
        store.add_state(k, x)
        r = rewards(x, rng)
        n_obs = min(int(rng.integers(1, N_ACTIONS + 1)), tuples - written)
        for a in sorted(rng.choice(N_ACTIONS, size=n_obs, replace=False)):
            store.add_outcome(Outcome(state_id=k, action=int(a), reward=float(r[a])),
                              'selection')
        written += n_obs
        k += 1


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.strip().split('\n')[0])
    ap.add_argument('--tuples', type=int, default=2000)
    ap.add_argument('--m', type=int, default=16)
    ap.add_argument('--max-depth', type=int, default=3, help='tree depth limit')
    ap.add_argument('--lam', type=float, default=0.005)
    ap.add_argument('--iterations', type=int, default=15)
    ap.add_argument('--encoder-epochs', type=int, default=200)
    ap.add_argument('--dir', default=None, help='directory of the store (default: a temp '
                                                'dir on disk, so the fsyncs are real)')
    ap.add_argument('--seed', type=int, default=0)
    args = ap.parse_args()

    import torch
    torch.set_num_threads(1)
    workdir = tempfile.mkdtemp(dir=args.dir, prefix='itrs-bench-')
    path = os.path.join(workdir, 'bench.sqlite')
    store = Store(path)
    prefill(store, args.tuples, args.seed)
    n_states = store.n_states()

    # Encoder retraining on the pre-filled data, timed on its own (median of 3).
    arrays = store.load_arrays(N_ACTIONS)
    enc_times = []
    for _ in range(3):
        t0 = time.perf_counter()
        EncoderBinariser(m=args.m, epochs=args.encoder_epochs).fit(arrays.X, arrays.R,
                                                                   seed=args.seed)
        enc_times.append(time.perf_counter() - t0)

    # Loose epsilon/delta so the leaves stay unresolved: every iteration simulates.
    cfg = ITRSConfig(epsilon=0.05, delta=0.05, binariser='encoder', m=args.m,
                     encoder_epochs=args.encoder_epochs, max_depth=args.max_depth,
                     lam=args.lam, tree_time_limit=None, stop_when_resolved=False,
                     encoder_retrain_every=100000, seed=args.seed)
    sim = InstantWorld()
    tr = Trainer(sim, store, cfg)
    tr.run(1, train_at_end=False)            # the initial state; fits the encoder once
    tr.retrain()
    rows = []
    for _ in range(args.iterations):
        sim.sim_seconds = 0.0
        train0 = tr.train_seconds
        enc0 = tr.encoder_seconds
        t0 = time.perf_counter()
        rec = tr.step()
        total = time.perf_counter() - t0
        retrain = (tr.train_seconds - train0) + (tr.encoder_seconds - enc0)
        rows.append((total - sim.sim_seconds, retrain, total - sim.sim_seconds - retrain,
                     len(rec.simulated) + int(rec.transition_counted), rec.n_leaves))

    # Leaf lookup + SelectActions alone (microseconds).
    x = sim.observe()
    reps = 2000
    t0 = time.perf_counter()
    for _ in range(reps):
        _leaf, counts, means = tr.model.leaf_information(x)
        bandits.select_actions(counts, means, max(tr.t, 1), cfg.delta)
    lookup_us = (time.perf_counter() - t0) / reps * 1e6

    med = statistics.median(r[0] for r in rows)
    print(f'ITRS iteration overhead (simulator excluded): tuples={args.tuples} '
          f'states={n_states} d=65 n={N_ACTIONS} m={args.m} depth={args.max_depth} '
          f'lam={args.lam} iterations={args.iterations} store dir={os.path.dirname(workdir)}')
    print(f'{"quantity":44s} {"median":>10s} {"max":>10s}')
    for name, col in (('iteration (s)', 0), ('  tree retrain + RemainingLeaves (s)', 1),
                      ('  observe/encode/lookup/select/store (s)', 2)):
        vals = [r[col] for r in rows]
        print(f'{name:44s} {statistics.median(vals):10.4f} {max(vals):10.4f}')
    print(f'{"  outcomes written per iteration":44s} '
          f'{statistics.median(r[3] for r in rows):10.1f}')
    print(f'{"  tree leaves":44s} {statistics.median(r[4] for r in rows):10.1f}')
    print(f'{"leaf lookup + SelectActions (us)":44s} {lookup_us:10.1f}')
    print(f'{"encoder retrain, " + str(args.encoder_epochs) + " epochs (s)":44s} '
          f'{statistics.median(enc_times):10.4f} {max(enc_times):10.4f}')
    print(f'{"iteration / target 0.5 s":44s} {med / 0.5:10.3f}')
    store.close()
    shutil.rmtree(workdir, ignore_errors=True)


if __name__ == '__main__':
    main()
