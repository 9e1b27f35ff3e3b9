r"""
Experiment 2 (section VII.B, Fig. "performance"): calls to reach a test accuracy.

ITRS (the paper's algorithm) against Naive; bench/fair_count.py gives the same
comparison in physics runs at equal checkpoints (issue #12).

Both start from 4 fully simulated states (``initial_states=4``) and grow the dataset
one state of the replayed training trailers at a time (the same state stream,
``--transition``), retraining the encoder and the reward-sensitive tree and
scoring it on the held-out test trailers after every iteration (``--every``). ITRS
rejects simulations by NUSE; rejected runs do not count. The simulations needed for
an accuracy level are those spent when the test accuracy first reached the level and
then held it for ``--consecutive`` (10) successive evaluations
(``itrs_ros.core.itrs.simulations_to_reach``). A run stops at ``--max-sims`` simulations
(the paper's Naive needed about 2400 for 74 %) or after ``--max-states-factor``
passes over the training states. The reduction is 1 - ITRS / Naive per level, over the
seeds where both reached it.

    .venv/bin/python -m bench.exp_reduction --table data/standard.sqlite --seeds 10 \
        --json /tmp/itrs-results/exp_reduction.json --plot docs/exp_reduction.png
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import sys
import time

from bench import experiments_common as ec
from itrs_ros.core.itrs import learning_curve, simulations_to_reach, Trainer
from itrs_ros.core.store import Store
import numpy as np
from sim_bridge.replay import ReplaySimulator


def one_run(split: ec.Split, method: str, base, seed: int, args, workdir: str, max_states: int,
            log) -> list[tuple[int, int, float, float]]:
    cfg = dataclasses.replace(base, seed=seed, budget=args.max_sims, max_iterations=max_states)
    path = os.path.join(workdir, f'{method}-{seed}.sqlite')
    t0 = time.perf_counter()
    last = [t0]

    with Store(path) as st:
        tr = Trainer(ReplaySimulator(split.train), st, cfg, method=method)
        points = []

        # learning_curve evaluates every `every` iterations; progress every ~20 s.
        def progress():
            now = time.perf_counter()
            if now - last[0] > 20:
                last[0] = now
                log(f'    {method} seed {seed}: {tr.counters.iterations} states, '
                    f'{tr.counters.simulations} sims [{now - t0:.0f} s]')

        orig_step = tr.step

        def step():
            rec = orig_step()
            progress()
            return rec
        tr.step = step
        points = learning_curve(tr, split.X_test, split.R_test, every=args.every)
    os.remove(path)
    out = [(it, sims, ev.accuracy, ev.reward_pct) for it, sims, ev in points]
    best = max((p[2] for p in out), default=math.nan)
    log(f'  {method:>6s} seed {seed:2d}: {out[-1][1] if out else 0} sims, {len(out)} '
        f'evaluations, best accuracy {best:.3f}, final {out[-1][2] if out else math.nan:.3f} '
        f'[{time.perf_counter() - t0:.0f} s]')
    return out


def to_reach(curve, level: float, consecutive: int):
    from itrs_ros.core.itrs import Evaluation
    pts = [(it, sims, Evaluation(0, acc, rew)) for it, sims, acc, rew in curve]
    return simulations_to_reach(pts, level, consecutive)


def analyse(curves: dict, levels, consecutive: int) -> list[dict]:
    rows = []
    for level in levels:
        row = {'level': round(float(level), 4)}
        per = {}
        for method, runs in curves.items():
            per[method] = [to_reach(c, level, consecutive) for c in runs]
            row[method] = ec.mean_ci([v for v in per[method] if v is not None])
            row[method + '_reached'] = sum(v is not None for v in per[method])
        pairs = [(i, n) for i, n in zip(per.get('itrs', []), per.get('naive', []))
                 if i is not None and n is not None and n > 0]
        row['paired'] = len(pairs)
        row['reduction_pct'] = ec.mean_ci([100.0 * (1.0 - i / n) for i, n in pairs])
        if pairs:
            row['reduction_of_means_pct'] = 100.0 * (1.0 - np.mean([i for i, _ in pairs]) /
                                                     np.mean([n for _, n in pairs]))
        else:
            row['reduction_of_means_pct'] = math.nan
        rows.append(row)
    return rows


def table(rows: list[dict], n_seeds: int) -> str:
    body = []
    for r in rows:
        if r['naive_reached'] == 0 and r['itrs_reached'] == 0:
            continue
        body.append([f"{r['level'] * 100:.0f} %",
                     f"{ec.fmt_ci(*r['naive'], 0)} ({r['naive_reached']}/{n_seeds})",
                     f"{ec.fmt_ci(*r['itrs'], 0)} ({r['itrs_reached']}/{n_seeds})",
                     f"{ec.fmt_ci(*r['reduction_pct'], 1)} ({r['paired']})",
                     f"{r['reduction_of_means_pct']:.1f}" if math.isfinite(
                         r['reduction_of_means_pct']) else 'n/a'])
    return ec.markdown_table(['test accuracy', 'Naive sims (seeds reached)',
                              'ITRS sims (seeds reached)', 'reduction % (paired seeds)',
                              '1 - mean ITRS / mean Naive (%)'], body)


def plot(rows: list[dict], path: str, title: str, curves: dict) -> None:
    plt = ec.plot_style()
    fig, axes = plt.subplots(1, 2, figsize=(9.0, 3.4))
    ax = axes[0]
    n_seeds = max(len(runs) for runs in curves.values())
    for method in ('naive', 'itrs'):
        # Solid: levels every seed reached; hollow markers: reached by some seeds only
        # (their mean is over those seeds).
        full = [r for r in rows if r[method + '_reached'] == n_seeds]
        part = [r for r in rows if 0 < r[method + '_reached'] < n_seeds]
        c = ec.COLORS[method]
        lv = [r['level'] * 100 for r in full]
        m = np.array([r[method][0] for r in full])
        h = np.array([r[method][1] for r in full])
        ax.plot(lv, m, 'o-', ms=3, color=c, label=f'{method} (all seeds)')
        ax.fill_between(lv, np.maximum(m - h, 0), m + h, color=c, alpha=0.2)
        if part:
            ax.plot([r['level'] * 100 for r in part], [r[method][0] for r in part], 'o',
                    ms=4, mfc='none', color=c, label=f'{method} (some seeds)')
    ax.set_xlabel('test accuracy held for 10 iterations (%)')
    ax.set_ylabel('simulator calls needed')
    ax.legend(fontsize=8)
    ax = axes[1]
    for method, runs in curves.items():
        for k, c in enumerate(runs):
            ax.plot([p[1] for p in c], [p[2] * 100 for p in c], color=ec.COLORS[method],
                    lw=0.6, alpha=0.5, label=method if k == 0 else None)
    ax.set_xlabel('simulator calls')
    ax.set_ylabel('test accuracy (%)')
    ax.legend(fontsize=8)
    fig.suptitle(title, fontsize=9)
    ec.save_figure(fig, path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ec.add_common_args(ap)
    ap.add_argument('--first-seed', type=int, default=0,
                    help='stream seeds first-seed .. first-seed+seeds-1 (parts run apart merge '
                         'with --from-json A,B)')
    ap.add_argument('--initial-states', type=int, default=4)
    ap.add_argument('--max-sims', type=int, default=2500)
    ap.add_argument('--every', type=int, default=1, help='evaluate every k iterations')
    ap.add_argument('--consecutive', type=int, default=10)
    ap.add_argument('--levels', default='0.50:1.00:0.01', help='lo:hi:step accuracy levels')
    ap.add_argument('--bound', default='paper', help='ITRS radius rule')
    ap.add_argument('--title', default=None)
    args = ap.parse_args(argv)
    run, split, info, max_states = ec.replay_setup('exp_reduction', args)
    base = dataclasses.replace(ec.base_config(args, initial_states=args.initial_states),
                               bound=args.bound)
    curves: dict[str, list] = {'naive': [], 'itrs': []}
    if args.from_json:              # re-make the table and figure of finished runs, merged
        import json
        for path in args.from_json.split(','):
            with open(path) as f:
                for method, per_seed in json.load(f)['curves'].items():
                    curves[method].extend(per_seed)
        args.seeds = len(curves['naive'])
    else:
        for method in curves:
            for seed in range(args.first_seed, args.first_seed + args.seeds):
                curves[method].append(one_run(split, method, base, seed, args, run.workdir(),
                                              max_states, run.log))
            run.log(f'# {method} done [{run.elapsed:.0f} s]')
    lo, hi, step = (float(v) for v in args.levels.split(':'))
    levels = np.round(np.arange(lo, hi + 1e-9, step), 4)
    rows = analyse(curves, levels, args.consecutive)
    md = table(rows, args.seeds)
    print(md)
    if args.plot:
        plot(rows, args.plot, args.title or ec.title_prefix(args.table) +
             f'Experiment 2: calls to reach an accuracy ({info["train_trailers"]} training / '
             f'{info["test_trailers"]} test trailers, {args.seeds} seeds, start 4 states)',
             curves)
        run.log(f'# wrote {args.plot}')
    run.finish({'split': info, 'curves': curves, 'levels': rows, 'markdown': md})
    return 0


if __name__ == '__main__':
    sys.exit(main())
