r"""
Experiment 1 (section VII.A, Table I): accuracy with a limited simulator budget.

Naive, Random Rejector and ITRS replay the training trailers of the oracle table (the
same state stream; ``--transition``: the counted commit by default, 'stream' the
ablation) until each budget of physics runs is spent; the model trained on the data
collected so far (encoder + reward-sensitive tree) is scored on the held-out test
trailers: test accuracy (the chosen action is a best action, ties count) and reward
percentage of the oracle. Mean and 95 % Student-t interval over ``--seeds`` stream
seeds. ``--bounds paper,kl`` adds ITRS with the KL radius (bandits.RADIUS_RULES['kl'])
as a fourth curve.

    .venv/bin/python -m bench.exp_budget --table data/standard.sqlite \
        --seeds 10 --json /tmp/itrs-results/exp_budget.json --plot docs/exp_budget.png
"""

from __future__ import annotations

import sys

from bench import experiments_common as ec


def variants(bounds: list[str], methods: list[str]) -> list[ec.Variant]:
    out = []
    for m in methods:
        if m == 'itrs':
            for b in bounds:
                label = 'itrs' if b == 'paper' else f'itrs-{b}'
                out.append(ec.Variant(label, 'itrs', (('bound', b),)))
        else:
            out.append(ec.Variant(m, m))
    return out


def summarise(runs: dict, budgets: list[int]) -> dict:
    """{label: {budget: {accuracy: (mean, half), reward_pct: ..., sims: ...}}}."""
    out = {}
    for label, per_seed in runs.items():
        out[label] = {}
        for k, b in enumerate(budgets):
            pts = [r[k] for r in per_seed]
            out[label][b] = {q: ec.mean_ci([p[q] for p in pts])
                             for q in ('accuracy', 'reward_pct', 'sims', 'states')}
    return out


def tables(summary: dict, budgets: list[int]) -> str:
    parts = []
    for q, name, scale in (('accuracy', 'Test accuracy (%)', 100.0),
                           ('reward_pct', 'Reward (% of the oracle)', 1.0),
                           ('sims', 'Simulations actually spent', 1.0)):
        rows = []
        for label, per in summary.items():
            rows.append([label] + [ec.fmt_ci(per[b][q][0] * scale, per[b][q][1] * scale,
                                             0 if q == 'sims' else 1) for b in budgets])
        parts.append(f'**{name}**, mean ± 95 % interval over seeds\n\n' +
                     ec.markdown_table(['method'] + [str(b) for b in budgets], rows))
    return '\n\n'.join(parts)


def plot(summary: dict, budgets: list[int], path: str, title: str) -> None:
    plt = ec.plot_style()
    fig, axes = plt.subplots(1, 2, figsize=(9.0, 3.4))
    for ax, q, ylabel, scale in ((axes[0], 'accuracy', 'test accuracy (%)', 100.0),
                                 (axes[1], 'reward_pct', 'reward (% of oracle)', 1.0)):
        for label, per in summary.items():
            m = [per[b][q][0] * scale for b in budgets]
            h = [per[b][q][1] * scale for b in budgets]
            c = ec.COLORS.get(label)
            style = {'ls': '--', 'marker': 's', 'ms': 4, 'mfc': 'none'} if label.endswith('-kl') \
                else {'ls': '-', 'marker': 'o', 'ms': 3}
            ax.plot(budgets, m, label=label, color=c, **style)
            ax.fill_between(budgets, [a - e for a, e in zip(m, h)],
                            [a + e for a, e in zip(m, h)], alpha=0.2, color=c)
        ax.set_xlabel('simulator call budget')
        ax.set_ylabel(ylabel)
    axes[0].legend(fontsize=8)
    fig.suptitle(title, fontsize=9)
    ec.save_figure(fig, path)


def main(argv=None) -> int:
    ap = ec.budget_parser(__doc__)
    ap.add_argument('--methods', default='naive,random,itrs')
    ap.add_argument('--bounds', default='paper', help="ITRS radius rules, e.g. 'paper,kl'")
    args = ap.parse_args(argv)
    run, info, budgets, runs = ec.budget_runs(
        'exp_budget', args, variants(args.bounds.split(','), args.methods.split(',')))
    summary = summarise(runs, budgets)
    md = tables(summary, budgets)
    print(md)
    if args.plot:
        plot(summary, budgets, args.plot, args.title or ec.title_prefix(args.table) +
             f'Experiment 1: limited budget ({info["train_trailers"]} training / '
             f'{info["test_trailers"]} test trailers, {args.seeds} seeds)')
        run.log(f'# wrote {args.plot}')
    run.finish({'split': info, 'budgets': budgets, 'runs': runs,
                'summary': {k: {str(b): v for b, v in per.items()} for k, per in summary.items()},
                'markdown': md})
    return 0


if __name__ == '__main__':
    sys.exit(main())
