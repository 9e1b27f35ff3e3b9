r"""
States met again, offline: what a recorded trailer come round again should run.

The trainer draws its trailers at random, so the replay's trailers come round again:
at 1044 physics runs the stream has met about 620 distinct states of a fold's ~860,
300 of them more than once. ``bench.one_per_state`` meets each state once; here the
stream is the trainer's with its repeats (:func:`met_rows`). A state met for the first
time runs the action run least so far; a state met again runs, by the rule
(:func:`next_action`):

- 'least': the least run of the actions not yet run on it (the loop's balance);
- 'partner': when one action of ``--pair`` was run on it and the other was not, the
  other. The two sweeps' residuals correlate at 0.88 (``bench.residuals``), so a pair
  on one state estimates their difference, which the sweep leaf decides on, with far
  less noise than two states do; on a state met again the pair costs no new state;
- 'plausible': every meeting by ``plausible_action`` with the run counts (the loop's
  'plausible_leaf' on a single leaf), its reward model refitted every ``--refit`` runs.

An action already run on the state costs nothing (the commit reuses it), and so does
a state with every action run. At each budget of physics runs the default learner
(``fair_count.checkpoint_fit``) is fitted on what was run and scored on the fold's
held-out trailers; every rule is paired with the first, by (fold, seed).

Example::

    python -m bench.revisits --rules least,partner --seeds 10 --fold-seed 0

No ROS imports.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
from multiprocessing import get_context
import sys
import time
from typing import Optional

from bench import experiments_common as ec
from bench.fair_count import add_split_args, checkpoint_fit, fold_splits
from itrs_ros.core.itrs import ITRSConfig
from itrs_ros.core.itrs.sampling import plausible_action
from itrs_ros.core.itrs.trainer import episode_seed, reward_model
import numpy as np
from sim_bridge.replay import OracleTable, ReplaySimulator

RULES = ('least', 'partner', 'plausible')


def met_rows(table: OracleTable, seed: int, steps: int) -> np.ndarray:
    """Return the first ``steps`` rows the trainer meets (seed's episodes), repeats kept."""
    sim = ReplaySimulator(table)
    row_of = {int(s): i for i, s in enumerate(table.state_ids.tolist())}
    out: list[int] = []
    episode = 0
    sim.reset(episode_seed(seed, episode))
    while len(out) < steps:
        if sim.done:
            episode += 1
            sim.reset(episode_seed(seed, episode))
            continue
        out.append(row_of[sim.state_id])
        sim.simulate(sim.state_id, 0, commit=True)
    return np.asarray(out, dtype=np.int64)


def next_action(rule: str, ran: dict[int, float], counts: np.ndarray,
                partner: dict[int, int], plausible: Optional[int] = None) -> Optional[int]:
    """
    Return the action a state runs under ``rule``, or None when it costs no run.

    ``ran`` holds the rewards already run on the state, ``counts`` the runs of each
    action so far, ``partner`` each paired action's other, ``plausible`` the
    'plausible' rule's choice (None: no model yet, the least run rule).
    """
    fresh = [a for a in range(counts.size) if a not in ran]
    if not fresh:
        return None
    if rule == 'plausible' and plausible is not None:
        return None if plausible in ran else plausible
    if rule == 'partner':
        others = [partner[a] for a in sorted(ran) if a in partner and partner[a] in fresh]
        if others:
            return others[0]
    return min(fresh, key=lambda a: (counts[a], a))


def _arrays(runs: dict[int, dict[int, float]], Xa: np.ndarray,
            n: int) -> tuple[np.ndarray, np.ndarray]:
    rows = list(runs)
    R = np.full((len(rows), n), np.nan)
    for k, r in enumerate(rows):
        for a, v in runs[r].items():
            R[k, a] = v
    return Xa[rows], R


def one_run(job: dict) -> list[dict]:
    """Run one (rule, fold, seed) along the stream and score it at every budget."""
    ec.limit_threads()
    split = job['split']
    names = list(split.train.action_names)
    n = len(names)
    a, b = (names.index(s) for s in job['pair'])
    partner = {a: b, b: a}
    Xa = split.train.features.astype(float)
    Ra = split.train.reward.astype(float)
    cfg = dataclasses.replace(ITRSConfig(), seed=job['seed'])
    budgets = job['budgets']
    runs: dict[int, dict[int, float]] = {}
    counts = np.zeros(n)
    spent, model, fitted, out = 0, None, -1, []
    for i in met_rows(split.train, job['seed'], 8 * max(budgets)):
        choice = None
        if job['rule'] == 'plausible':
            if runs and spent // job['refit'] != fitted:
                fitted, model = spent // job['refit'], reward_model(*_arrays(runs, Xa, n), cfg)
            choice = plausible_action(model, Xa[i], list(range(n)), runs.get(i, {}),
                                      cfg.plausible_width, counts)
        ran = runs.setdefault(int(i), {})
        act = next_action(job['rule'], ran, counts, partner, choice)
        if act is None:
            continue
        ran[act] = float(Ra[i, act])
        counts[act] += 1
        spent += 1
        if spent in budgets:
            X, R = _arrays(runs, Xa, n)
            pct, _ = checkpoint_fit(X, R, cfg, split.X_test, split.R_test)
            out.append({'rule': job['rule'], 'fold': job['fold'], 'seed': job['seed'],
                        'runs': spent, 'reward_pct': pct, 'states': len(runs),
                        'paired': sum(a in r and b in r for r in runs.values())})
            if spent == max(budgets):
                break
    return out


def main(argv=None) -> int:
    """Print each rule's reward at every budget, paired with the first rule."""
    ap = argparse.ArgumentParser(description=__doc__.strip().split('\n\n')[0])
    add_split_args(ap, workers=2)
    ap.add_argument('--rules', default='least,partner')
    ap.add_argument('--pair', default='sweep/sweep_long',
                    help="'partner': the two actions, a/b, whose pair a state met again completes")
    ap.add_argument('--refit', type=int, default=25,
                    help="'plausible': runs between refits of its reward model")
    ap.add_argument('--budgets', default='261,400,600,900,1044')
    args = ap.parse_args(argv)
    rules = args.rules.split(',')
    if set(rules) - set(RULES):
        raise SystemExit(f'--rules: choose from {RULES}')
    if args.refit < 1:
        raise SystemExit('--refit: must be >= 1')
    splits = fold_splits(ec.load_table(args.table), args.folds, args.fold_seed)
    pair = tuple(args.pair.split('/'))
    names = list(splits[0].train.action_names)
    if len(pair) != 2 or pair[0] == pair[1] or set(pair) - set(names):
        raise SystemExit(f'--pair: two of {names} as a/b, got {args.pair!r}')
    budgets = sorted(int(b) for b in args.budgets.split(','))
    jobs = [{'rule': r, 'fold': k, 'seed': s, 'split': splits[k], 'pair': pair,
             'refit': args.refit, 'budgets': budgets}
            for r, k, s in itertools.product(rules, range(args.folds), range(args.seeds))]
    t0 = time.perf_counter()
    with get_context('fork').Pool(max(1, args.workers)) as pool:
        results = [p for ps in pool.imap_unordered(one_run, jobs) for p in ps]
    at = {(p['rule'], p['fold'], p['seed'], p['runs']): p for p in results}
    rows = []
    for r in rules:
        cells = []
        for b in budgets:
            ps = [at[k] for k in at if k[0] == r and k[3] == b]
            diff = [p['reward_pct'] - at[(rules[0], p['fold'], p['seed'], b)]['reward_pct']
                    for p in ps if (rules[0], p['fold'], p['seed'], b) in at]
            cell = ec.fmt_ci(*ec.mean_ci([p['reward_pct'] for p in ps]), digits=2)
            if r != rules[0]:
                cell += ' ({:+.2f} ± {:.2f})'.format(*ec.mean_ci(diff))
            cells.append(cell + f"; {np.mean([p['states'] for p in ps]):.0f} states, "
                         f"{np.mean([p['paired'] for p in ps]):.0f} paired")
        rows.append([r] + cells)
    print(f'# {args.folds} folds (fold seed {args.fold_seed}) x {args.seeds} seeds, stream '
          f'order with states met again, pair {args.pair}, '
          f'{time.perf_counter() - t0:.0f} s; (paired against {rules[0]})')
    print(ec.markdown_table(['rule'] + [f'{b} runs' for b in budgets], rows))
    return 0


if __name__ == '__main__':
    sys.exit(main())
