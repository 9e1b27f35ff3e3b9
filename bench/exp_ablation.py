r"""
Experiment 3 (section VII.C): reward-sensitive vs misclassification tree.

Both trees are trained under ITRS (the paper's algorithm, ITRSConfig.paper()).

Both variants run ITRS on the same replayed state stream (``--transition``);
the tree is fitted with ``criterion='reward'`` (a leaf takes the action with the
highest mean observed reward, the objective is 1 - policy value) or
``criterion='misclassification'`` (each sample labelled with its best observed action,
majority label per leaf). The criterion also drives ITRS's own sampling (leaves and
their NUSE statistics differ), as in the paper. Scored on the held-out test trailers:
reward percentage of the oracle (the paper: 83.78 % vs 81.74 %) and accuracy, at each
budget, mean and 95 % interval over seeds, and averaged over the budgets.

    .venv/bin/python -m bench.exp_ablation --table data/standard.sqlite --seeds 10 \
        --json /tmp/itrs-results/exp_ablation.json --plot docs/exp_ablation.png
"""

from __future__ import annotations

import sys

from bench import exp_budget
from bench import experiments_common as ec
import numpy as np


VARIANTS = (ec.Variant('itrs-reward', 'itrs', (('criterion', 'reward'),)),
            ec.Variant('itrs-misclassification', 'itrs', (('criterion', 'misclassification'),)))


def main(argv=None) -> int:
    args = ec.budget_parser(__doc__).parse_args(argv)
    run, info, budgets, runs = ec.budget_runs('exp_ablation', args, VARIANTS)
    summary = exp_budget.summarise(runs, budgets)
    # Averaged over budgets: per seed, the mean over budgets, then mean and CI over seeds.
    avg_rows = []
    averages = {}
    for label, per_seed in runs.items():
        rew = ec.mean_ci([float(np.mean([p['reward_pct'] for p in r])) for r in per_seed])
        acc = ec.mean_ci([float(np.mean([p['accuracy'] for p in r])) * 100 for r in per_seed])
        averages[label] = {'reward_pct': rew, 'accuracy_pct': acc}
        avg_rows.append([label, ec.fmt_ci(*rew, 2), ec.fmt_ci(*acc, 1)])
    a, b = (averages[v.label]['reward_pct'][0] for v in VARIANTS)
    md = (exp_budget.tables(summary, budgets) + '\n\n**Averaged over the budgets**\n\n' +
          ec.markdown_table(['tree', 'reward (% of the oracle)', 'test accuracy (%)'],
                            avg_rows) +
          f'\n\nreward-sensitive / misclassification reward ratio: {a / b:.4f} '
          f'(the paper: 83.78 / 81.74 = {83.78 / 81.74:.4f})')
    print(md)
    if args.plot:
        title = args.title or (
            ec.title_prefix(args.table) + f'Experiment 3: tree criterion under ITRS '
            f'({info["train_trailers"]} training / {info["test_trailers"]} test trailers, '
            f'{args.seeds} seeds)')
        exp_budget.plot(summary, budgets, args.plot, title)
        run.log(f'# wrote {args.plot}')
    run.finish({'split': info, 'budgets': budgets, 'runs': runs, 'averages': averages,
                'summary': {k: {str(b): v for b, v in per.items()} for k, per in summary.items()},
                'markdown': md})
    return 0


if __name__ == '__main__':
    sys.exit(main())
