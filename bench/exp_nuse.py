r"""
Experiment 4 (section VII.D, Fig. "nuse"): (epsilon, delta)-PAC NUSE, synthetic problem.

Also the KL radius against the paper's.

ITRS (Algorithm 4, default TransitionState 'best_observed') runs on
``itrs_ros.core.synthetic.SyntheticProblem`` (50 binary features, 3 actions, the best action
of every hidden part has mean 0.9, Bernoulli rewards) with delta = 0.05,
epsilon = 0.35, binary features used as they are (identity map), the reward-sensitive
tree, until no leaf is unresolved (line 6) or ``--max-iterations``. Every iteration
records, at the leaf of the current state, max_{j in chi} r_hat_j,t and
max_i eps_i,t (Algorithm 3 line 13); the figure plots r_hat with the band
[max r_hat - max eps, max r_hat + max eps] against the true 0.9, and the coverage is
the fraction of NUSE iterations (a finite radius) whose band holds 0.9.

The same runs with ``bound='kl'`` (bandits.kl_radius) give the comparison of the
radius rules: simulations until every leaf is resolved, test accuracy and reward %
of the oracle on held-out states (true means), and the accuracy reached at equal
simulation budgets. ``--settings`` adds other (epsilon, delta) pairs to that
comparison (the trailer's 0.45, 0.45 by default).

    .venv/bin/python -m bench.exp_nuse --seeds 10 --json /tmp/itrs-results/exp_nuse.json \
        --plot docs/exp_nuse.png --plot-bounds docs/exp_bounds_synthetic.png
"""

from __future__ import annotations

import argparse
import math
import os
import sys

from bench import experiments_common as ec
from itrs_ros.core.itrs import evaluate, ITRSConfig, Trainer
from itrs_ros.core.store import Store
from itrs_ros.core.synthetic import SyntheticProblem
import numpy as np


CHECK_BUDGETS = (100, 200, 300, 400, 600, 800, 1000, 1500, 2000, 3000)


def one_run(seed: int, bound: str, epsilon: float, delta: float, args, workdir: str,
            log) -> dict:
    """ITRS on problem ``seed``: the NUSE trace, the resolution point, the curve."""
    problem = SyntheticProblem(seed=seed, n_features=50, n_actions=3, depth=args.depth_true,
                               best_mean=args.best_mean)
    X_test, M_test = problem.sample_states(args.test_states, stream_seed=10 ** 6 + seed)
    # --base paper: Algorithm 4 as published; --base default: the levers of ITRSConfig()
    # (annealed stages after L_t = 0, so the run goes on to --max-iterations).
    make = ITRSConfig.paper if args.base == 'paper' else ITRSConfig
    cfg = make(epsilon=epsilon, delta=delta, binariser='identity', lam=args.lam,
               max_depth=args.max_depth, tree_time_limit=args.tree_time_limit,
               seed=seed, bound=bound, max_iterations=args.max_iterations,
               stop_when_resolved=True)
    path = os.path.join(workdir, f'nuse-{bound}-{epsilon}-{delta}-{seed}.sqlite')
    curve = []
    with Store(path) as st:
        tr = Trainer(problem, st, cfg, method='itrs')

        def cb(trainer, rec):
            if trainer.counters.iterations % args.every == 0 and trainer.model is not None:
                ev = evaluate(trainer.model, X_test, M_test)
                curve.append((trainer.counters.simulations, ev.accuracy, ev.reward_pct))

        rep = tr.run(callback=cb)
        ev = evaluate(tr.model, X_test, M_test)
        curve.append((tr.counters.simulations, ev.accuracy, ev.reward_pct))
        hist = [r for r in tr.history if r.phase == 'itrs']
    os.remove(path)
    trace = [(r.t, r.max_mean, r.max_radius, len(r.simulated), r.simulations) for r in hist]
    finite = [(m, e) for _t, m, e, _s, _c in trace if math.isfinite(e) and math.isfinite(m)]
    covered = [abs(m - args.best_mean) <= e for m, e in finite]
    out = {'seed': seed, 'bound': bound, 'epsilon': epsilon, 'delta': delta,
           'sims': rep.simulations, 'iterations': rep.counters.iterations, 'stopped': rep.stopped,
           'rejected_states': rep.counters.rejected_states, 'leaves': rep.n_leaves,
           'accuracy': ev.accuracy, 'reward_pct': ev.reward_pct,
           'coverage': float(np.mean(covered)) if covered else math.nan,
           'covered_iterations': int(sum(covered)), 'nuse_iterations': len(finite),
           'trace': trace, 'curve': curve}
    log(f'  {bound:>5s} eps {epsilon} delta {delta} problem {seed:2d}: {rep.stopped} after '
        f'{rep.counters.iterations} iterations, {rep.simulations} sims, acc {ev.accuracy:.3f}, '
        f'reward {ev.reward_pct:.2f} %, coverage {out["coverage"]:.4f} '
        f'({out["covered_iterations"]}/{len(finite)})')
    return out


def accuracy_at(curve, budget: int) -> float:
    """Accuracy of the last checkpoint that had spent at most ``budget`` simulations."""
    acc = [a for s, a, _r in curve if s <= budget]
    return acc[-1] if acc else math.nan


def plot_nuse(runs: dict, best: float, path: str) -> None:
    plt = ec.plot_style()
    bounds = list(runs)
    fig, axes = plt.subplots(1, len(bounds), figsize=(4.6 * len(bounds), 3.4), squeeze=False)
    for ax, bound in zip(axes[0], bounds):
        r = runs[bound]
        t = np.array([x[0] for x in r['trace']], dtype=float)
        m = np.array([x[1] for x in r['trace']], dtype=float)
        e = np.array([x[2] for x in r['trace']], dtype=float)
        ok = np.isfinite(m) & np.isfinite(e)
        ax.fill_between(t[ok], (m - e)[ok], (m + e)[ok], color='tab:blue', alpha=0.2,
                        linewidth=0, label=r'$\max\hat r \pm \max_i\epsilon_{i,t}$')
        ax.plot(t[ok], m[ok], color='tab:blue', lw=0.8, label=r'$\max_{j\in\chi}\hat r_{j,t}$')
        ax.axhline(best, color='tab:red', lw=1.0, label=f'true best mean {best}')
        ax.set_ylim(-0.1, 1.9)
        ax.set_xlabel('ITRS iteration t')
        ax.set_title(f"radius '{bound}': coverage {r['coverage'] * 100:.2f} % "
                     f"({r['covered_iterations']}/{r['nuse_iterations']})", fontsize=9)
        ax.legend(fontsize=7, loc='upper right')
    first = runs[bounds[0]]
    fig.suptitle(f"NUSE on the synthetic problem (seed {first['seed']}, "
                 f"$\\delta$={first['delta']}, $\\epsilon$={first['epsilon']})",
                 fontsize=9)
    ec.save_figure(fig, path)


def plot_bounds(curves: dict, budgets, path: str, title: str) -> None:
    plt = ec.plot_style()
    fig, ax = plt.subplots(figsize=(5.2, 3.4))
    for (label, color), per_budget in curves.items():
        m = np.array([per_budget[b][0] for b in budgets]) * 100
        h = np.array([per_budget[b][1] for b in budgets]) * 100
        if label.startswith('kl'):
            style = {'ls': '--', 'marker': 's', 'ms': 4, 'mfc': 'none'}
        else:
            style = {'ls': '-', 'marker': 'o', 'ms': 3}
        ax.plot(budgets, m, label=label, color=color, **style)
        ax.fill_between(budgets, m - h, m + h, alpha=0.15, color=color)
    ax.set_xscale('log')
    ax.set_xlabel('simulations spent')
    ax.set_ylabel('test accuracy (%)')
    ax.legend(fontsize=7)
    ax.set_title(title, fontsize=9)
    ec.save_figure(fig, path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split('\n\n')[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument('--seeds', type=int, default=10, help='problem seeds 0..k-1')
    ap.add_argument('--epsilon', type=float, default=0.35)
    ap.add_argument('--delta', type=float, default=0.05)
    ap.add_argument('--best-mean', type=float, default=0.9)
    ap.add_argument('--depth-true', type=int, default=2, help='depth of the hidden partition')
    ap.add_argument('--max-depth', type=int, default=3, help='tree depth limit')
    ap.add_argument('--lam', type=float, default=0.005)
    ap.add_argument('--tree-time-limit', type=float, default=60.0)
    ap.add_argument('--max-iterations', type=int, default=3000)
    ap.add_argument('--test-states', type=int, default=2000)
    ap.add_argument('--every', type=int, default=5, help='learning-curve checkpoint interval')
    ap.add_argument('--bounds', default='paper,kl')
    ap.add_argument('--base', default='paper', choices=('paper', 'default'),
                    help="'paper': ITRSConfig.paper(); 'default': ITRSConfig()'s levers")
    ap.add_argument('--settings', default='0.45:0.45',
                    help="extra 'epsilon:delta' pairs for the bound comparison ('' for none)")
    ap.add_argument('--settings-seeds', type=int, default=5)
    ap.add_argument('--json', default=None)
    ap.add_argument('--plot', default=None, help='the NUSE figure (PNG)')
    ap.add_argument('--plot-bounds', default=None, help='accuracy vs simulations, both radii')
    ap.add_argument('--workdir', default=None)
    ap.add_argument('--from-json', default=None,
                    help='no new runs: tables and figures from the --json of an earlier run '
                         '(same --seeds/--settings)')
    args = ap.parse_args(argv)
    ec.limit_threads()
    run = ec.Run('exp_nuse', args)
    bounds = args.bounds.split(',')
    settings = [(args.epsilon, args.delta, args.seeds)]
    for s in filter(None, args.settings.split(',')):
        e, d = (float(v) for v in s.split(':'))
        settings.append((e, d, args.settings_seeds))
    if args.from_json:              # re-make the tables and figures of a finished run
        import json
        with open(args.from_json) as f:
            results = json.load(f)['results']
        run.log(f'# {len(results)} runs read from {args.from_json}')
    else:
        results = []
        for epsilon, delta, k in settings:
            for bound in bounds:
                for seed in range(k):
                    results.append(one_run(seed, bound, epsilon, delta, args, run.workdir(),
                                           run.log))
                run.log(f'# {bound} eps {epsilon} delta {delta} done [{run.elapsed:.0f} s]')

    rows, comparison = [], {}
    colors = {('paper', 0): 'tab:blue', ('kl', 0): 'tab:green', ('paper', 1): 'tab:purple',
              ('kl', 1): 'tab:olive'}
    curves = {}
    for si, (epsilon, delta, _k) in enumerate(settings):
        for bound in bounds:
            rs = [r for r in results if r['bound'] == bound and r['epsilon'] == epsilon
                  and r['delta'] == delta]
            stats = {q: ec.mean_ci([r[q] for r in rs]) for q in
                     ('sims', 'iterations', 'accuracy', 'reward_pct', 'coverage')}
            resolved = sum(r['stopped'] == 'resolved' for r in rs)
            comparison[f'{bound} eps={epsilon} delta={delta}'] = stats
            rows.append([f'{bound}', f'{epsilon}', f'{delta}', f'{len(rs)}',
                         f'{resolved}/{len(rs)}',
                         ec.fmt_ci(*stats['sims'], 0), ec.fmt_ci(*stats['iterations'], 0),
                         ec.fmt_ci(stats['accuracy'][0] * 100, stats['accuracy'][1] * 100, 1),
                         ec.fmt_ci(*stats['reward_pct'], 2),
                         ec.fmt_ci(stats['coverage'][0] * 100, stats['coverage'][1] * 100, 2)])
            curves[(f'{bound} (eps {epsilon}, delta {delta})',
                    colors.get((bound, si), None))] = {
                b: ec.mean_ci([accuracy_at(r['curve'], b) for r in rs]) for b in CHECK_BUDGETS}
    md = ec.markdown_table(['radius', 'epsilon', 'delta', 'problems', 'resolved',
                            'simulations to resolve', 'iterations', 'test accuracy (%)',
                            'reward (% oracle)', 'NUSE coverage of 0.9 (%)'], rows)
    # Savings of the KL radius at equal accuracy: simulations to resolution, per setting.
    sav_rows = []
    for epsilon, delta, _k in settings:
        p = comparison.get(f'paper eps={epsilon} delta={delta}')
        q = comparison.get(f'kl eps={epsilon} delta={delta}')
        if p and q:
            sav_rows.append([f'{epsilon}', f'{delta}', f'{p["sims"][0]:.0f}',
                             f'{q["sims"][0]:.0f}',
                             f'{100 * (1 - q["sims"][0] / p["sims"][0]):.1f} %',
                             f'{p["accuracy"][0] * 100:.1f} / {q["accuracy"][0] * 100:.1f}'])
    md_sav = ec.markdown_table(['epsilon', 'delta', 'sims (paper)', 'sims (kl)',
                                'saved by kl', 'accuracy paper / kl (%)'], sav_rows)
    acc_rows = []
    for (label, _c), per in curves.items():
        acc_rows.append([label] + [ec.fmt_ci(per[b][0] * 100, per[b][1] * 100, 1)
                                   for b in CHECK_BUDGETS])
    md_acc = ec.markdown_table(['radius'] + [str(b) for b in CHECK_BUDGETS], acc_rows)
    allcov = [r for r in results if r['epsilon'] == args.epsilon and r['delta'] == args.delta]
    cov_total = {b: (sum(r['covered_iterations'] for r in allcov if r['bound'] == b),
                     sum(r['nuse_iterations'] for r in allcov if r['bound'] == b)) for b in bounds}
    text = (md + "\n\nSimulations to resolve every leaf, KL radius vs the paper's\n\n" + md_sav +
            '\n\nTest accuracy (%) at equal simulation budgets (last checkpoint within the '
            'budget; mean ± 95 % interval)\n\n' + md_acc + '\n\nPooled NUSE coverage: ' +
            ', '.join(f'{b}: {c}/{n} = {100 * c / max(n, 1):.3f} %'
                      for b, (c, n) in cov_total.items()))
    print(text)
    if args.plot:
        first = {b: next(r for r in results if r['bound'] == b and r['seed'] == 0 and
                         r['epsilon'] == args.epsilon and r['delta'] == args.delta)
                 for b in bounds}
        plot_nuse(first, args.best_mean, args.plot)
        run.log(f'# wrote {args.plot}')
    if args.plot_bounds:
        plot_bounds(curves, list(CHECK_BUDGETS), args.plot_bounds,
                    'Synthetic problem: test accuracy vs simulations, by radius rule')
        run.log(f'# wrote {args.plot_bounds}')
    for r in results:            # keep the JSON small: traces only for the plotted seed
        if r['seed'] != 0:
            r.pop('trace', None)
    if args.from_json:
        run.args.json = None           # never overwrite the source
    run.finish({'results': results, 'comparison': comparison, 'coverage': cov_total,
                'markdown': text})
    return 0


if __name__ == '__main__':
    sys.exit(main())
