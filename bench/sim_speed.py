"""
Speed and perception benchmarks of the PyBullet trailer simulator (single process).

1. Seconds per action vs box count: ``--actions-per-size`` trials (commit=False,
   alternating PICK and SWEEP, each followed by committing the PICK to move on) per
   trailer size; a trial includes the world rebuild. With ``--compare-dynamic`` the
   same trials run with every box dynamic (no static back boxes), side by side.
2. Perception per observation: the sensor's voxel fill (``sim_bridge.voxels``) and the
   features (``itrs_ros.core.perception.features_from_grid``), per trailer size.
3. (``--episode-boxes N``) actions to empty an N-box trailer when every state tries
   all actions and commits the best.
4. Correlation of EHCPBU with the boxes a PICK actually unloaded over ``--picks``
   picks: on each state of seeded episodes the PICK is tried, then PICK or SWEEP is
   committed (seeded, 1/3 SWEEP) to move on.

    .venv/bin/python -m bench.sim_speed                  # full run
    .venv/bin/python -m bench.sim_speed --sizes 100,300 --actions-per-size 4 --picks 30
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from itrs_ros.core import perception
import numpy as np
from sim_bridge.trailer import TrailerConfig
from sim_bridge.trailer_sim import TrailerSimulator
from sim_bridge.voxels import voxelize


def per_action(n: int, seed: int, k: int, config: TrailerConfig) -> tuple[float, float, int]:
    sim = TrailerSimulator(n_boxes=n, seed=seed, config=config)
    times, unloaded = [], 0
    t_build = time.perf_counter()
    sim._build(sim.state_id)                 # one rebuild, timed on its own
    t_build = time.perf_counter() - t_build
    for i in range(k):
        a = i % 2
        t0 = time.perf_counter()
        o = sim.simulate(sim.state_id, a)
        times.append(time.perf_counter() - t0)
        unloaded += o.boxes_unloaded
        if a == 1:
            sim.simulate(sim.state_id, 0, commit=True)
    sim.close()
    return float(np.mean(times)), t_build, unloaded


def perception_times(n: int, seed: int, reps: int) -> tuple[float, float, tuple]:
    sim = TrailerSimulator(n_boxes=n, seed=seed)
    t, rec = sim.trailer(), sim.record()
    args = (t.sizes[rec.ids], rec.positions, rec.orientations, t.config.width, t.depth,
            t.config.height, sim.voxel_size)
    voxelize(*args)
    t0 = time.perf_counter()
    for _ in range(reps):
        occ, res, org = voxelize(*args)
    t_fill = (time.perf_counter() - t0) / reps
    perception.features_from_grid(occ, res, org)
    t0 = time.perf_counter()
    for _ in range(reps):
        perception.features_from_grid(occ, res, org)
    t_feat = (time.perf_counter() - t0) / reps
    sim.close()
    return t_fill, t_feat, occ.shape


def correlation(picks: int, n: int,
                first_seed: int) -> tuple[float, np.ndarray, np.ndarray, float]:
    E, U = [], []
    t0 = time.perf_counter()
    seed = first_seed
    sim = TrailerSimulator(n_boxes=n, seed=seed)
    while len(E) < picks:
        if sim.done or sim.n_boxes_remaining < 5:
            seed += 1
            sim.reset(seed)
        f = sim.features()
        o = sim.simulate(sim.state_id, 0)
        E.append(f.ehcpbu)
        U.append(o.boxes_unloaded)
        rng = np.random.default_rng([seed, len(E)])
        sim.simulate(sim.state_id, 1 if rng.random() < 1 / 3 else 0, commit=True)
    E, U = np.array(E), np.array(U)
    r = float(np.corrcoef(E, U)[0, 1]) if E.std() > 0 and U.std() > 0 else float('nan')
    return r, E, U, time.perf_counter() - t0


def episode(n: int, seed: int, max_steps: int = 2000) -> tuple[int, int, float, float, int]:
    sim = TrailerSimulator(n_boxes=n, seed=seed)
    t0, steps, total = time.perf_counter(), 0, 0.0
    while not sim.done and steps < max_steps:
        outs = [sim.simulate(sim.state_id, a) for a in range(len(sim.action_names))]
        best = max(range(len(outs)), key=lambda a: (outs[a].reward, -a))
        total += sim.simulate(sim.state_id, best, commit=True).reward
        steps += 1
    return (steps, sim.n_boxes_remaining, total / max(steps, 1), time.perf_counter() - t0,
            sim.physics_runs)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.strip().split('\n\n')[0])
    ap.add_argument('--sizes', default='100,300,600,1000')
    ap.add_argument('--actions-per-size', type=int, default=8)
    ap.add_argument('--seed', type=int, default=0)
    ap.add_argument('--compare-dynamic', action='store_true',
                    help='also time every box dynamic (slow at 600-1000 boxes)')
    ap.add_argument('--perception-reps', type=int, default=10)
    ap.add_argument('--episode-boxes', type=int, default=0, help='0: skip the episode table')
    ap.add_argument('--picks', type=int, default=200)
    ap.add_argument('--corr-boxes', type=int, default=200)
    a = ap.parse_args(argv)
    sizes = [int(s) for s in a.sizes.split(',') if s]
    print(f'# sim_speed: sizes {sizes}, {a.actions_per_size} actions per size, seed {a.seed}, '
          f'picks {a.picks} on {a.corr_boxes}-box trailers; cpus {os.cpu_count()}, '
          f'load average at start {os.getloadavg()[0]:.2f}')
    cfg = TrailerConfig()
    dyn = TrailerConfig(static_margin=100.0)
    print('\n## seconds per action (trial incl. rebuild), single process')
    head = f'{"boxes":>6} {"s/action":>9} {"rebuild s":>10} {"unloaded":>9}'
    print(head + (f' {"all dynamic":>12} {"speed-up":>9}' if a.compare_dynamic else ''))
    for n in sizes:
        s, b, u = per_action(n, a.seed, a.actions_per_size, cfg)
        line = f'{n:>6} {s:>9.2f} {b:>10.3f} {u:>9}'
        if a.compare_dynamic:
            sd, _, _ = per_action(n, a.seed, a.actions_per_size, dyn)
            line += f' {sd:>12.2f} {sd / s:>8.1f}x'
        print(line, flush=True)
    print(f'\n## perception per observation (mean of {a.perception_reps})')
    print(f'{"boxes":>6} {"grid":>14} {"voxel fill ms":>14} {"features ms":>12} {"total ms":>9}')
    for n in sizes:
        tf, tp, shape = perception_times(n, a.seed, a.perception_reps)
        print(f'{n:>6} {"x".join(map(str, shape)):>14} {tf * 1e3:>14.1f} {tp * 1e3:>12.1f} '
              f'{(tf + tp) * 1e3:>9.1f}', flush=True)
    if a.episode_boxes:
        steps, left, mean_r, el, runs = episode(a.episode_boxes, a.seed)
        print(f'\n## best-action episode of a {a.episode_boxes}-box trailer (seed {a.seed})')
        print(f'{steps} actions committed ({runs} runs, {el:.0f} s), {left} boxes left, '
              f'mean committed reward {mean_r:.3f}')
    if a.picks > 0:
        r, E, U, el = correlation(a.picks, a.corr_boxes, a.seed)
        print(f'\n## EHCPBU vs boxes picked ({len(E)} picks, {a.corr_boxes}-box trailers, '
              f'{el:.0f} s)')
        print(f'pearson r = {r:.3f}   (paper: 0.525)')
        print(f'EHCPBU mean {E.mean():.2f} sd {E.std():.2f}; boxes picked mean {U.mean():.2f}, '
              f'histogram {np.bincount(U).tolist()}')
    print(f'\n# load average at end {os.getloadavg()[0]:.2f}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
