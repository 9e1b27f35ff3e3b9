r"""
Checkpoint learners scored on the data the loop collected (``bench.fair_count --dump``).

The fair count fits one learner at every checkpoint for every method. A change of that
learner alone (the tree's penalty, the reward-bits map, the reward model) can be
measured without running the loop again: each dumped run's D at a checkpoint is fitted
with every learner and scored on the run's held-out trailers, and the learners are
compared run by run (paired by fold seed, fold and seed). Each learner is also fitted
on Naive's dumped data at 1044 runs, so that target 1's bar is the one that learner
gives Naive: a learner that lifts the default and Naive alike does not bring target 1
nearer.

It answers for the checkpoint model only. A setting that the trainer also uses (its
reward model chooses the arms; its tree and map decide NUSE's leaves) changes what the
loop collects, so a lever found here still needs the loop (``bench.fair_count
--variants ... --learner ...``).

    python -m bench.fair_count --folds 4 --seeds 10 --variants default,naive \
        --budgets 150,200,261,300,400,500,600,800,1044 --workers 2 --dump /tmp/dumps
    python -m bench.learner_replay --dumps /tmp/dumps --budgets 261,300,400 \
        --learners default,default+reward_bits_mirror=1,default+lam=0.01

No ROS imports.
"""

from __future__ import annotations

import argparse
import dataclasses
import glob
import json
from multiprocessing import get_context
import os
import re
import sys
import time

from bench import experiments_common as ec
from bench.fair_count import checkpoint_reward, DUMP_SLASH, variant_config
import numpy as np

NAME = re.compile(r'(?P<variant>.+)_fs(?P<fs>\d+)_k(?P<fold>\d+)_s(?P<seed>\d+)\.npz$')


def runs_of(folder: str) -> list[dict]:
    """Return the dumped runs of a folder, each with its variant, fold seed, fold and seed."""
    out = []
    for path in sorted(glob.glob(os.path.join(folder, '*.npz'))):
        m = NAME.match(os.path.basename(path))
        if m:
            variant = m['variant'].replace(DUMP_SLASH, '/')
            out.append({'path': path, 'variant': variant, 'fold_seed': int(m['fs']),
                        'fold': int(m['fold']), 'seed': int(m['seed'])})
    return out


def score(job: tuple[dict, int, str]) -> tuple[tuple, float]:
    """Fit one learner on one run's D at one checkpoint; return its held-out reward (%)."""
    run, budget, learner = job
    ec.limit_threads()
    with np.load(run['path']) as d:
        if f'X{budget}' not in d.files:
            raise SystemExit(f'{run["path"]}: checkpoint {budget} was not dumped')
        X, R, X_test, R_test = d[f'X{budget}'], d[f'R{budget}'], d['X_test'], d['R_test']
    cfg = dataclasses.replace(variant_config(learner)[1], seed=run['seed'])
    key = (run['variant'], run['fold_seed'], run['fold'], run['seed'], budget, learner)
    return key, checkpoint_reward(X, R, cfg, X_test, R_test)


def report(scores: dict, runs: list[dict], variant: str, budgets: list[int],
           learners: list[str], bar_budget: int) -> list[str]:
    """Return the table lines: per fold seed, checkpoint and learner."""
    lines = []
    for fs in sorted({r['fold_seed'] for r in runs}):
        mine = [r for r in runs if r['variant'] == variant and r['fold_seed'] == fs]
        naive = [r for r in runs if r['variant'] == 'naive' and r['fold_seed'] == fs]
        bar = {lr: (float(np.mean([scores[('naive', fs, r['fold'], r['seed'], bar_budget, lr)]
                                   for r in naive])) if naive else float('nan'))
               for lr in learners}
        lines.append(f'## fold seed {fs}: {len(mine)} {variant} runs, {len(naive)} naive runs')
        head = ['learner', f"Naive's bar ({bar_budget} runs)"] + [f'{b} runs' for b in budgets]
        rows = []
        for lr in learners:
            row = [lr, f'{bar[lr]:.2f}']
            for b in budgets:
                v = [scores[(variant, fs, r['fold'], r['seed'], b, lr)] for r in mine]
                d = [scores[(variant, fs, r['fold'], r['seed'], b, lr)]
                     - scores[(variant, fs, r['fold'], r['seed'], b, learners[0])] for r in mine]
                cell = ec.fmt_ci(*ec.mean_ci(v), digits=2)
                if lr != learners[0]:
                    cell += ' ({:+.2f} ± {:.2f})'.format(*ec.mean_ci(d))
                row.append(f'{cell}, bar {float(np.mean(v)) - bar[lr]:+.2f}')
            rows.append(row)
        lines.append(ec.markdown_table(head, rows))
        if naive and len(learners) > 1:
            paired = []
            for lr in learners[1:]:
                d = [scores[('naive', fs, r['fold'], r['seed'], bar_budget, lr)]
                     - scores[('naive', fs, r['fold'], r['seed'], bar_budget, learners[0])]
                     for r in naive]
                paired.append('{} {:+.2f} ± {:.2f}'.format(lr, *ec.mean_ci(d)))
            lines.append(f"Naive's bar against {learners[0]}'s, paired: " + '; '.join(paired))
    return lines


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.strip().split('\n\n')[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--dumps', required=True, help='folder written by bench.fair_count --dump')
    ap.add_argument('--learners', default='default',
                    help='comma-separated variants whose learners are compared; the first '
                         'is the reference of the paired differences')
    ap.add_argument('--variant', default='default', help='the dumped method to score')
    ap.add_argument('--budgets', default='261,300,400')
    ap.add_argument('--bar-budget', type=int, default=1044,
                    help="the checkpoint of Naive's dumped runs that sets target 1's bar")
    ap.add_argument('--workers', type=int, default=1)
    ap.add_argument('--json', default=None, help='every score, one row per fit')
    args = ap.parse_args(argv)
    learners = [lr for lr in args.learners.split(',') if lr]
    for lr in learners:
        variant_config(lr)                         # an unknown field fails here, not later
    budgets = sorted(int(b) for b in args.budgets.split(','))
    runs = runs_of(args.dumps)
    if not any(r['variant'] == args.variant for r in runs):
        raise SystemExit(f'{args.dumps}: no dumped {args.variant!r} runs')
    jobs = [(r, b, lr) for r in runs if r['variant'] == args.variant
            for b in budgets for lr in learners]
    jobs += [(r, args.bar_budget, lr) for r in runs if r['variant'] == 'naive' for lr in learners]
    t0 = time.perf_counter()
    with get_context('fork').Pool(max(1, args.workers)) as pool:
        scores = dict(pool.imap_unordered(score, jobs, chunksize=4))
    print(f'# {len(jobs)} fits, {time.perf_counter() - t0:.0f} s; each cell: mean ± 95 % '
          f'over the runs (paired difference to {learners[0]}), then the mean minus that '
          "learner's own Naive bar")
    if args.json:
        keys = ('variant', 'fold_seed', 'fold', 'seed', 'budget', 'learner')
        with open(args.json, 'w') as f:
            json.dump([dict(zip(keys, k), reward_pct=v) for k, v in sorted(scores.items())],
                      f, indent=1)
    lines = report(scores, runs, args.variant, budgets, learners, args.bar_budget)
    print('\n\n'.join(lines))
    return 0


if __name__ == '__main__':
    sys.exit(main())
