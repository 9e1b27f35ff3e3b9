r"""
Record the standard oracle dataset.

Every action's outcome at every state of many seeded unload episodes, stored with
``itrs_ros.core.store`` (the replay source of the experiments and the paper's standard
test dataset).

Each trailer seed is one episode (``sim_bridge.oracle.run_episode``): at each state
the features and the outcome of every action are recorded, then one action is
committed to move on, by ``--rule`` (default ``mixed``: a seeded random action with
probability ``--epsilon``, else the best one; see ``sim_bridge.oracle``), until the
trailer is empty, ``--max-steps`` states were recorded, or 20 committed actions in a
row unloaded nothing.

Store layout: as ``sim_bridge.replay`` documents (``kind='oracle'`` outcome rows, the
committed one flagged, terminal states as feature-only rows), plus meta ``dataset``
(the arguments that shape the data) and ``trailer/<seed>`` per finished trailer.
Read it back with ``OracleTable.from_store(Store(path))``.

Resumable: finished trailers are skipped; in an unfinished one, every state whose
outcomes are all stored is only committed again (one run instead of one per action),
and only missing outcomes are written. Re-running with other data-shaping arguments
on the same file is refused.

Parallel: ``--workers`` processes each run whole trailers; the main process is the
only store writer and commits every outcome as it arrives. Progress goes to stderr.

    .venv/bin/python -m bench.make_standard_dataset --out data/standard.sqlite   # the standard one

    # the first, plain table (data/plain_pick_sweep.sqlite):
    .venv/bin/python -m bench.make_standard_dataset --out data/plain_pick_sweep.sqlite \
        --trailers 16 --actions pick,sweep --max-steps 400 --epsilon 0.3 \
        --fallen-fraction 0.05 --fallen-max 6 --fallen-zone 1.2 --fallen-stacked 0
"""

from __future__ import annotations

import argparse
from dataclasses import replace
import multiprocessing as mp
import os
from pathlib import Path
import queue
import signal
import sys
import time
import traceback

from itrs_ros.core.store import Store
import numpy as np


# The standard dataset: the paper's PICK and SWEEP, each at the heuristic's point / reach
# and at a second one, on trailers whose front has partly collapsed onto the floor (up to
# a fifth of the boxes, some on top of others), over the first 40 decisions of each
# trailer, half of the committed actions random. On plain trailers with PICK and SWEEP
# only, PICK is best in 86 % of the states and every method learns "always pick".
STANDARD_ACTIONS = ('pick', 'pick_low', 'sweep', 'sweep_long')
STANDARD_FALLEN = {'fallen_fraction_max': 0.2, 'fallen_max': 24, 'fallen_zone': 1.6,
                   'fallen_stacked': 0.3}


def boxes_for(seed: int, spec: str) -> int:
    """Box count of trailer ``seed``: a fixed 'N' or a seeded draw from 'LO-HI'."""
    if '-' in spec:
        lo, hi = (int(v) for v in spec.split('-', 1))
        if lo > hi:
            raise ValueError(f'--boxes {spec!r}: low end above high end')
        return int(np.random.default_rng([int(seed), 7919]).integers(lo, hi + 1))
    return int(spec)


def _interrupt(signum, frame):
    # SIGTERM unwinds like Ctrl-C: the workers are stopped and the store closed.
    raise KeyboardInterrupt


def worker(tasks, results, args: dict, skip: dict, parent: int) -> None:
    from sim_bridge.oracle import run_episode
    from sim_bridge.trailer_sim import TrailerSimulator
    sims: dict[int, TrailerSimulator] = {}
    while True:
        seed = tasks.get()
        if seed is None:
            return
        try:
            n = boxes_for(seed, args['boxes'])
            sim = sims.get(n)
            if sim is None:
                from sim_bridge.trailer import TrailerConfig
                config = TrailerConfig(depth=args['trailer_depth'] or None, **args['fallen'])
                sim = sims[n] = TrailerSimulator(n_boxes=n, seed=seed, actions=args['actions'],
                                                 voxel_size=args['voxel_size'], config=config)
            steps = 0
            for row in run_episode(sim, seed, max_steps=args['max_steps'], rule=args['rule'],
                                   epsilon=args['epsilon'], skip=skip):
                if os.getppid() != parent:      # the recorder is gone: nobody stores this
                    return
                results.put(('row', seed, n, steps, row))
                steps += 1
            results.put(('done', seed, n, steps, bool(sim.done), sim.physics_runs))
        except Exception:
            results.put(('error', seed, traceback.format_exc()))


def existing(store: Store, n_actions: int) -> tuple[dict, set]:
    """Complete states (id -> committed action) and the stored (state, action) pairs."""
    per: dict[int, dict[int, bool]] = {}
    for r in store.outcomes(kind='oracle'):
        per.setdefault(r.outcome.state_id, {})[r.outcome.action] = \
            per.get(r.outcome.state_id, {}).get(r.outcome.action, False) or r.outcome.committed
    skip = {}
    for sid, acts in per.items():
        com = [a for a, c in acts.items() if c]
        if len(acts) == n_actions and com:
            skip[sid] = com[0]
    pairs = {(sid, a) for sid, acts in per.items() for a in acts}
    return skip, pairs


def describe(path: str) -> dict:
    """
    Summarise what a recorded table holds.

    Trailers, states, runs, and how often each action is a best one (ties count for
    every tied action) or the only best one.
    """
    from sim_bridge.replay import OracleTable
    with Store(path, readonly=True) as st:
        table = OracleTable.from_store(st)
        shape = st.get_meta('dataset')
        finished = sum(1 for s in set(table.seed.tolist())
                       if (st.get_meta(f'trailer/{s}') or {}).get('done'))
    R = table.reward[np.all(np.isfinite(table.reward), axis=1)]
    best = R >= R.max(axis=1, keepdims=True) - 1e-12
    single = best.sum(axis=1) == 1
    return {'dataset': shape, 'trailers': len(table.episodes()), 'finished_trailers': finished,
            'states': int(table.n_states), 'complete_states': int(len(R)),
            'outcomes': int(np.isfinite(table.reward).sum()),
            'actions': list(table.action_names),
            'best_share': dict(zip(table.action_names, best.mean(axis=0).round(3).tolist())),
            'only_best_share': dict(zip(table.action_names,
                                        (best & single[:, None]).mean(axis=0).round(3).tolist())),
            'tied_states_share': round(float(1 - single.mean()), 3),
            'mean_reward': dict(zip(table.action_names, R.mean(axis=0).round(4).tolist())),
            'oracle_mean_reward': round(float(R.max(axis=1).mean()), 4)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description='\n\n'.join(__doc__.split('\n\n')[:2]),
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--out', help='store file (created or resumed)')
    ap.add_argument('--describe', metavar='PATH',
                    help='print what a recorded table holds and exit')
    ap.add_argument('--trailers', type=int, default=48, help='number of trailer seeds')
    ap.add_argument('--first-seed', type=int, default=0)
    ap.add_argument('--boxes', default='100-400', help="box count 'N' or range 'LO-HI'")
    ap.add_argument('--actions', default=','.join(STANDARD_ACTIONS),
                    help='comma-separated action names')
    ap.add_argument('--max-steps', type=int, default=40, help='states per episode at most')
    ap.add_argument('--rule', default='mixed', choices=('best', 'random', 'mixed'))
    ap.add_argument('--epsilon', type=float, default=0.5)
    ap.add_argument('--voxel-size', type=float, default=0.05)
    ap.add_argument('--trailer-depth', type=float, default=8.0,
                    help='fixed trailer depth [m] (0: the pile depth + 1.7 m). Fixed, every grid '
                         'has the same extent, so depth features mean the same in every trailer')
    ap.add_argument('--fallen-fraction', type=float,
                    default=STANDARD_FALLEN['fallen_fraction_max'],
                    help='TrailerConfig.fallen_fraction_max: up to this share of the boxes lie '
                         'on the floor in front of the face')
    ap.add_argument('--fallen-max', type=int, default=STANDARD_FALLEN['fallen_max'],
                    help='TrailerConfig.fallen_max: at most this many fallen boxes')
    ap.add_argument('--fallen-zone', type=float, default=STANDARD_FALLEN['fallen_zone'],
                    help='TrailerConfig.fallen_zone: metres of floor in front of the face they '
                         'share')
    ap.add_argument('--fallen-stacked', type=float, default=STANDARD_FALLEN['fallen_stacked'],
                    help='TrailerConfig.fallen_stacked: share of them lying on another fallen box')
    ap.add_argument('--workers', type=int, default=max(1, min(2, os.cpu_count() or 1)))
    a = ap.parse_args(argv)
    if a.describe:
        import json
        print(json.dumps(describe(a.describe), indent=1))
        return 0
    if not a.out:
        ap.error('--out is required (or --describe PATH)')
    actions = tuple(s.strip() for s in a.actions.split(',') if s.strip())
    from sim_bridge.actions import parse_action
    for name in actions:
        parse_action(name)
    for seed in (a.first_seed, a.first_seed + a.trailers - 1):
        n = boxes_for(seed, a.boxes)
        if not 10 <= n <= 1000:
            raise SystemExit(f'--boxes {a.boxes!r}: box counts must be in [10, 1000]')
    if a.trailers < 1 or a.workers < 1 or a.max_steps < 1:
        raise SystemExit('--trailers, --workers and --max-steps must be >= 1')
    from sim_bridge.trailer import TrailerConfig, generate_trailer
    plain = TrailerConfig()
    fallen = {k: v for k, v in (('fallen_fraction_max', a.fallen_fraction),
                                ('fallen_max', a.fallen_max), ('fallen_zone', a.fallen_zone),
                                ('fallen_stacked', a.fallen_stacked)) if v != getattr(plain, k)}
    try:
        config = TrailerConfig(depth=a.trailer_depth or None, **fallen)
        config.validate()
        for seed in range(a.first_seed, a.first_seed + a.trailers):
            generate_trailer(seed, boxes_for(seed, a.boxes), config)
    except ValueError as e:
        raise SystemExit(f'trailer settings: {e}') from None
    shape = {'boxes': a.boxes, 'actions': list(actions), 'max_steps': a.max_steps,
             'rule': a.rule, 'epsilon': a.epsilon, 'voxel_size': a.voxel_size,
             'trailer_depth': a.trailer_depth}
    if fallen:
        # Only when not the plain trailer's: tables recorded before these existed resume.
        shape['fallen'] = fallen
    Path(a.out).parent.mkdir(parents=True, exist_ok=True)
    store = Store(a.out)
    old = store.get_meta('dataset')
    if old is not None and old != shape:
        raise SystemExit(f'{a.out} was recorded with {old}, not {shape}: use another --out')
    store.update_meta({'dataset': shape, 'action_names': list(actions),
                       'n_actions': len(actions)})
    seeds = [s for s in range(a.first_seed, a.first_seed + a.trailers)
             if not (store.get_meta(f'trailer/{s}') or {}).get('done')]
    skip, pairs = existing(store, len(actions))
    print(f'# {a.out}: {a.trailers} trailers from seed {a.first_seed} ({len(seeds)} to do, '
          f'{len(skip)} states already complete), boxes {a.boxes}, actions {list(actions)}, '
          f'rule {a.rule} eps {a.epsilon}, max {a.max_steps} states, {a.workers} workers',
          file=sys.stderr, flush=True)
    if not seeds:
        store.close()
        return 0
    ctx = mp.get_context('spawn')
    tasks, results = ctx.Queue(), ctx.Queue()
    for s in seeds:
        tasks.put(s)
    args = {'boxes': a.boxes, 'actions': actions, 'max_steps': a.max_steps, 'rule': a.rule,
            'epsilon': a.epsilon, 'voxel_size': a.voxel_size, 'trailer_depth': a.trailer_depth,
            'fallen': fallen}
    nw = min(a.workers, len(seeds))
    procs = [ctx.Process(target=worker, args=(tasks, results, args, skip, os.getpid()),
                         daemon=True)
             for _ in range(nw)]
    signal.signal(signal.SIGTERM, _interrupt)
    for p in procs:
        tasks.put(None)
        p.start()
    t0, last_print = time.time(), 0.0
    done = states = runs = errors = 0
    episodes = store.get_meta('oracle_episodes', {}) or {}
    try:
        while done + errors < len(seeds):
            try:
                msg = results.get(timeout=5.0)
            except queue.Empty:
                if not any(p.is_alive() for p in procs):
                    print('# all workers exited early', file=sys.stderr)
                    break
                continue
            if msg[0] == 'row':
                _, seed, n, step, row = msg
                if step == 0 and str(row.state_id) not in episodes:
                    episodes[str(row.state_id)] = seed
                    store.set_meta('oracle_episodes', episodes)
                if not row.skipped:
                    store.add_state(row.state_id, row.features, episode=seed, seed=seed,
                                    grid_meta={'n_boxes': n, 'step': step})
                    # The committed action's row first: a state cut short by a crash
                    # then already links its episode, and only trials are missing.
                    order = sorted(row.outcomes, key=lambda o: o.action != row.committed_action)
                    for o in order:
                        if (row.state_id, o.action) in pairs:
                            continue
                        com = o.action == row.committed_action
                        store.add_outcome(replace(o, committed=com), 'oracle')
                        pairs.add((row.state_id, o.action))
                        runs += 1
                    states += 1
            elif msg[0] == 'done':
                _, seed, n, steps, empty, sim_runs = msg
                store.set_meta(f'trailer/{seed}', {'done': True, 'states': steps,
                                                   'n_boxes': n, 'empty': empty})
                done += 1
                print(f'trailer {seed}: {n} boxes, {steps} states, '
                      f'{"emptied" if empty else "stopped at max steps"}',
                      file=sys.stderr, flush=True)
            else:
                errors += 1
                print(f'trailer {msg[1]} failed:\n{msg[2]}', file=sys.stderr, flush=True)
            now = time.time()
            if now - last_print > 10 or done + errors == len(seeds):
                last_print = now
                el = now - t0
                rate = runs / el * 60 if el > 0 else 0.0
                print(f'[{el:7.0f} s] trailers {done}/{len(seeds)}  states {states}  '
                      f'runs {runs}  ({rate:.1f} runs/min)', file=sys.stderr, flush=True)
    except KeyboardInterrupt:
        print(f'# interrupted after {states} states: the same command resumes', file=sys.stderr,
              flush=True)
        return 130
    finally:
        for p in procs:
            p.join(timeout=5)
            if p.is_alive():
                p.terminate()
                p.join(timeout=5)
        store.close()
    return 1 if errors else 0


if __name__ == '__main__':
    sys.exit(main())
