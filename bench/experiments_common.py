"""
Shared pieces of the section VII experiments (bench/exp_*.py).

- the oracle table from an itrs_ros store (``--table PATH``) and its held-out split by
  trailer (episode), never by state;
- one training run of a method on the replay of the training trailers, evaluated at
  simulation budgets (experiments 1 and 3) or after every iteration (experiment 2);
- mean and 95 % Student-t interval over seeds; markdown tables; the run header.

Same state stream (itrs_ros.core.itrs module docstring): every method replays the
training trailers with the same ``seed`` (a replay's next state does not depend on the
commit, whatever the transition rule), so all of them see the same states in the same
order and the same recorded reward for every action they try; ITRS and the Random
Rejector, which skip simulations, go further along the stream for the same budget
(section VII.A).

A development table (a seeded random oracle table, ``sim_bridge.random_table``) can
be written into a store with

    .venv/bin/python -m bench.experiments_common --make-dev-table /tmp/dev.sqlite

No ROS imports.
"""

from __future__ import annotations

import argparse
import dataclasses
from dataclasses import dataclass
import json
import math
import os
from pathlib import Path
import platform
import shutil
import sys
import tempfile
import time
from typing import Callable, Sequence

from itrs_ros.core.itrs import evaluate, ITRSConfig, Trainer
from itrs_ros.core.settings import add_arguments, values_from
from itrs_ros.core.store import Store
import numpy as np
from sim_bridge.replay import OracleTable, ReplaySimulator

ROOT = Path(__file__).resolve().parents[1]


# Section VII: "We use epsilon = 0.45 and delta = 0.45 in all our experiments."
PAPER_BUDGETS = (200, 300, 400, 500, 600, 700, 800, 900, 1044)   # Table I


def limit_threads() -> None:
    """One BLAS / torch thread: the machine is shared (2 cores)."""
    for var in ('OMP_NUM_THREADS', 'OPENBLAS_NUM_THREADS', 'MKL_NUM_THREADS'):
        os.environ.setdefault(var, '1')
    try:
        import torch
        torch.set_num_threads(1)
    except ImportError:                       # the identity binariser needs no torch
        pass


# ------------------------------------------------------------------------ the table

def load_table(path: str) -> OracleTable:
    """Return the oracle table held by the store at ``path`` (read-only)."""
    if not os.path.exists(path):
        raise SystemExit(f'--table {path!r}: no such file')
    with Store(path, readonly=True) as st:
        return OracleTable.from_store(st)


def title_prefix(path: str) -> str:
    """'DEVELOPMENT TABLE ...: ' for a table written by --make-dev-table, else ''."""
    with Store(path, readonly=True) as st:
        shape = st.get_meta('dataset') or {}
    return ("DEVELOPMENT TABLE (random, not the paper's data): "
            if isinstance(shape, dict) and shape.get('development') else '')


def load_runs(path: str) -> dict:
    """Return the per-seed results ('runs') of an earlier --json."""
    with open(path) as f:
        return json.load(f)['runs']


def subset(table: OracleTable, episodes: Sequence[int]) -> OracleTable:
    """Return the rows of the given episode indices (episode order kept)."""
    rows = np.flatnonzero(np.isin(table.episode, np.asarray(list(episodes), dtype=np.int64)))
    return OracleTable(
        action_names=table.action_names, state_ids=table.state_ids[rows],
        features=table.features[rows], episode=table.episode[rows], seed=table.seed[rows],
        committed_action=table.committed_action[rows], reward=table.reward[rows],
        boxes_unloaded=table.boxes_unloaded[rows], boxes_dropped=table.boxes_dropped[rows],
        damage=table.damage[rows], next_state_id=table.next_state_id[rows],
        trailer_empty=table.trailer_empty[rows])


def complete_rows(table: OracleTable) -> np.ndarray:
    """Rows with every action's reward recorded (terminal rows have none)."""
    return np.flatnonzero(np.all(np.isfinite(table.reward), axis=1))


@dataclass
class Split:
    """The held-out split by trailer: training replay and the standard test set."""

    train: OracleTable
    X_test: np.ndarray          # (N_test, d) features of the test trailers' states
    R_test: np.ndarray          # (N_test, n) every action's recorded reward (the oracle)
    train_episodes: list[int]
    test_episodes: list[int]

    def describe(self) -> dict:
        return {'train_trailers': len(self.train_episodes),
                'test_trailers': len(self.test_episodes),
                'train_states': int(complete_rows(self.train).size),
                'test_states': int(self.X_test.shape[0]),
                'n_actions': self.train.n_actions,
                'actions': list(self.train.action_names),
                'feature_dim': int(self.X_test.shape[1]),
                'test_best_action_share': [round(float(v), 3) for v in np.bincount(
                        np.argmax(self.R_test, axis=1), minlength=self.train.n_actions)
                        / max(1, self.R_test.shape[0])]}


def split_by_trailer(table: OracleTable, test_fraction: float = 0.25,
                     split_seed: int = 0) -> Split:
    """
    Split whole episodes (trailers) into a seeded held-out set and the rest.

    No test state's trailer is replayed in training.
    """
    n_ep = len(table.episodes())
    if n_ep < 2:
        raise SystemExit(f'the table has {n_ep} trailer(s): a split by trailer needs >= 2')
    ids = np.unique(table.episode)
    n_test = min(n_ep - 1, max(1, int(round(test_fraction * n_ep))))
    rng = np.random.default_rng([int(split_seed), 0x7E57])
    test = sorted(rng.choice(ids, size=n_test, replace=False).tolist())
    train = [int(e) for e in ids if e not in set(test)]
    test_table = subset(table, test)
    rows = complete_rows(test_table)
    if rows.size == 0:
        raise SystemExit('the test trailers hold no fully recorded state')
    return Split(train=subset(table, train), X_test=test_table.features[rows].astype(float),
                 R_test=test_table.reward[rows].astype(float), train_episodes=train,
                 test_episodes=[int(e) for e in test])


# ------------------------------------------------------------------------ training

@dataclass(frozen=True)
class Variant:
    """One curve of an experiment: a method and the config fields it changes."""

    label: str
    method: str                           # 'itrs' | 'naive' | 'random'
    overrides: tuple = ()                 # ((field, value), ...)

    def config(self, base: ITRSConfig) -> ITRSConfig:
        return dataclasses.replace(base, **dict(self.overrides))


# The ITRSConfig settings an experiment takes from its command line; options, defaults
# (the paper's), ranges and help come from the config's own declarations.
CONFIG_OPTIONS = ('epsilon', 'delta', 'binariser', 'm', 'encoder_epochs',
                  'encoder_retrain_every', 'lam', 'max_depth', 'tree_time_limit', 'transition')


def base_config(args: argparse.Namespace, **extra) -> ITRSConfig:
    """
    Return the paper's settings unless the command line says otherwise.

    Experiments 1-3 reproduce section VII, so they start from ITRSConfig.paper(), not
    from the default (the levers beyond the paper are compared in bench/fair_count.py).
    """
    chosen = values_from(ITRSConfig, vars(args), CONFIG_OPTIONS)
    return ITRSConfig.paper(**chosen, stop_when_resolved=False, skip_unchanged_retrain=True,
                            **extra)


def add_common_args(ap: argparse.ArgumentParser, seeds: int = 10) -> None:
    ap.add_argument('--table', required=True,
                    help='itrs_ros store holding the oracle table (kind=oracle outcomes)')
    ap.add_argument('--seeds', type=int, default=seeds, help='stream seeds 0..k-1')
    ap.add_argument('--test-fraction', type=float, default=0.25,
                    help='fraction of trailers held out for the test set')
    ap.add_argument('--split-seed', type=int, default=0)
    paper = ITRSConfig.paper()
    add_arguments(ap, ITRSConfig, CONFIG_OPTIONS,
                  **{name: getattr(paper, name) for name in CONFIG_OPTIONS})
    ap.add_argument('--max-states-factor', type=float, default=4.0,
                    help='a run stops after this many passes over the training states '
                         '(ITRS may reject most states once its leaves are resolved)')
    ap.add_argument('--json', default=None, help='write the results here')
    ap.add_argument('--plot', default=None, help='write the figure here (PNG)')
    ap.add_argument('--workdir', default=None, help='scratch directory of the run stores')
    ap.add_argument('--from-json', default=None,
                    help='PATH[:SRC=DST],...: runs of earlier --json files (merged; SRC=DST takes '
                         'one label, renamed); only the variants missing from them are run')


def run_budgets(split: Split, variant: Variant, base: ITRSConfig, seed: int,
                budgets: Sequence[int], workdir: str, max_states: int,
                log: Callable[[str], None] = print) -> list[dict]:
    """
    Train ``variant`` with stream ``seed`` and score it at every budget.

    The model trained on D is evaluated when each budget is spent (the run continues
    with the next budget from the same state; a budget is never exceeded). A run that
    ends before a budget (``max_states`` states seen) keeps its last model; ``sims``
    says what it really spent. The scored
    model's encoder is always fitted on D at the budget (also with
    ``encoder_retrain_every`` > 1, which only thins the retrains inside ITRS).
    """
    budgets = sorted(int(b) for b in budgets)
    cfg = dataclasses.replace(variant.config(base), seed=int(seed), budget=budgets[0],
                              max_iterations=int(max_states))
    path = os.path.join(workdir, f'{variant.label}-{seed}.sqlite')
    for suffix in ('', '-wal', '-shm'):
        if os.path.exists(path + suffix):
            os.remove(path + suffix)
    out = []
    t0 = time.perf_counter()
    with Store(path) as st:
        tr = Trainer(ReplaySimulator(split.train), st, cfg, method=variant.method)
        for b in budgets:
            tr.config = dataclasses.replace(tr.config, budget=b)
            rep = tr.run()
            if cfg.binariser == 'encoder' and cfg.encoder_retrain_every > 1:
                # The scored model always gets an encoder fitted on D at this budget: a
                # baseline retrains only here, so the cadence would otherwise keep its
                # first encoder for encoder_retrain_every budgets.
                tr.model = None
                tr.retrain()
            ev = evaluate(tr.model, split.X_test, split.R_test)
            out.append({'budget': b, 'sims': tr.counters.simulations,
                        'states': tr.counters.iterations, 'accuracy': ev.accuracy,
                        'reward_pct': ev.reward_pct, 'leaves': int(tr.model.tree.n_leaves),
                        'remaining': rep.remaining_leaves, 'stopped': rep.stopped})
            log(f'  {variant.label:>14s} seed {seed:2d} budget {b:5d}: '
                f'sims {out[-1]["sims"]:5d} states {out[-1]["states"]:5d} '
                f'acc {ev.accuracy:.3f} reward {ev.reward_pct:6.2f} %'
                f' leaves {out[-1]["leaves"]} [{time.perf_counter() - t0:6.1f} s]')
    os.remove(path)
    return out


# ------------------------------------------------------------------------ statistics

def mean_ci(values: Sequence[float]) -> tuple[float, float]:
    """Mean and the half-width of its 95 % Student-t interval (0 for one value)."""
    v = np.asarray([x for x in values if x is not None and math.isfinite(x)], dtype=float)
    if v.size == 0:
        return math.nan, math.nan
    if v.size == 1:
        return float(v[0]), 0.0
    from scipy import stats
    half = float(stats.t.ppf(0.975, v.size - 1) * v.std(ddof=1) / math.sqrt(v.size))
    return float(v.mean()), half


def fmt_ci(mean: float, half: float, digits: int = 1) -> str:
    if not math.isfinite(mean):
        return 'n/a'
    return f'{mean:.{digits}f} ± {half:.{digits}f}'


def markdown_table(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ['| ' + ' | '.join(header) + ' |', '|' + '|'.join('---' for _ in header) + '|']
    lines += ['| ' + ' | '.join(str(c) for c in r) + ' |' for r in rows]
    return '\n'.join(lines)


# ------------------------------------------------------------------------ bookkeeping

class Run:
    """Header, progress lines (stderr, flushed) and wall time of one experiment."""

    def __init__(self, name: str, args: argparse.Namespace) -> None:
        self.name = name
        self.args = args
        self.t0 = time.perf_counter()
        self.started = time.strftime('%Y-%m-%d %H:%M:%S UTC', time.gmtime())
        params = dict(sorted(vars(args).items()))
        self.log(f'# {name}: started {self.started} on {platform.node()} '
                 f'({os.cpu_count()} cpus), python {platform.python_version()}')
        self.log('# parameters: ' + json.dumps(params, default=str))
        self._tmp = None

    def log(self, msg: str) -> None:
        print(msg, file=sys.stderr, flush=True)

    @property
    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def workdir(self) -> str:
        if self._tmp is None:
            self._tmp = tempfile.mkdtemp(prefix=f'{self.name}-', dir=getattr(
                self.args, 'workdir', None))
        return self._tmp

    def finish(self, results: dict) -> dict:
        results = dict(results)
        results.update(experiment=self.name, started=self.started,
                       wall_seconds=round(self.elapsed, 1),
                       parameters=dict(vars(self.args)))
        path = getattr(self.args, 'json', None)
        if path:
            Path(path).parent.mkdir(parents=True, exist_ok=True)
            with open(path, 'w') as f:
                json.dump(results, f, indent=1, default=float)
            self.log(f'# wrote {path}')
        if self._tmp is not None:
            shutil.rmtree(self._tmp, ignore_errors=True)
        self.log(f'# {self.name}: wall time {self.elapsed:.1f} s')
        return results


def chosen_line(label: str, chosen: dict, names: Sequence[str]) -> str:
    """
    Return one line: at each budget, of the fits, how many choose each action.

    ``chosen`` maps a budget to the fits' (actions the policy chooses on the held-out
    states, its reward %); a budget without fits is left out. Each count is followed
    by the mean reward of the fits that choose the action and of those that do not.
    Where budgets have different numbers of fits (runs that stopped early), each
    budget says its own.
    """
    budgets = sorted(b for b in chosen if chosen[b])
    counts = {len(chosen[b]) for b in budgets}
    parts = []

    def mean(v):
        return f'{np.mean(v):.2f}' if v else '-'

    def fits(n):
        return f'{n} fit' + ('' if n == 1 else 's')

    for b in budgets:
        cells = []
        for a, name in enumerate(names):
            yes = [pct for acts, pct in chosen[b] if a in acts]
            no = [pct for acts, pct in chosen[b] if a not in acts]
            cells.append(f'{name} {len(yes)} ({mean(yes)} / {mean(no)})')
        own = '' if len(counts) == 1 else f' ({fits(len(chosen[b]))})'
        parts.append(f'{b}{own}: ' + ', '.join(cells))
    of = f'of {fits(counts.pop())}' if len(counts) == 1 else 'of the fits at each budget'
    return (f'# {label}, {of}, how many choose each action on the held-out '
            'states (mean reward % of those that do / do not): ' + '; '.join(parts))


def plot_style():
    import matplotlib
    matplotlib.use('Agg')
    import matplotlib.pyplot as plt
    plt.rcParams.update({'figure.dpi': 110, 'font.size': 9, 'axes.grid': True,
                         'grid.alpha': 0.3})
    return plt


COLORS = {'naive': 'tab:gray', 'random': 'tab:orange', 'itrs': 'tab:blue',
          'itrs-kl': 'tab:green', 'itrs-reward': 'tab:blue',
          'itrs-misclassification': 'tab:red'}


def replay_setup(name: str, args: argparse.Namespace) -> tuple['Run', Split, dict, int]:
    """
    Set up experiments 1-3.

    One thread, the run's log, the held-out split by trailer, and the cap on
    replayed states (--max-states-factor passes).
    """
    limit_threads()
    run = Run(name, args)
    split = split_by_trailer(load_table(args.table), args.test_fraction, args.split_seed)
    info = split.describe()
    run.log(f'# split by trailer: {info}')
    return run, split, info, int(args.max_states_factor * info['train_states'])


def budget_parser(doc: str) -> argparse.ArgumentParser:
    """Return the command line of experiments 1 and 3 (common args, --budgets, --title)."""
    ap = argparse.ArgumentParser(description=doc.split('\n\n')[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    add_common_args(ap)
    ap.add_argument('--budgets', default=','.join(map(str, PAPER_BUDGETS)))
    ap.add_argument('--title', default=None)
    return ap


def budget_runs(name: str, args: argparse.Namespace, variants: Sequence[Variant]):
    """
    Run experiments 1 and 3: every variant not in --from-json, every seed and budget.

    Returns the run's bookkeeping, the split's description, the sorted budgets and
    the runs by label.
    """
    run, split, info, max_states = replay_setup(name, args)
    budgets = sorted(int(b) for b in args.budgets.split(','))
    base = base_config(args)
    runs: dict[str, list] = resumed_runs(args)
    for v in missing(variants, runs):
        runs[v.label] = [run_budgets(split, v, base, seed, budgets, run.workdir(), max_states,
                                     run.log) for seed in range(args.seeds)]
        run.log(f'# {v.label} done [{run.elapsed:.0f} s]')
    return run, info, budgets, runs


def resumed_runs(args: argparse.Namespace) -> dict:
    """
    Return the runs of earlier invocations (--from-json PATH[:SRC=DST],...).

    They are merged in order (else {}). ``SRC=DST`` takes only label SRC of that
    file, as DST (experiment 3 reuses experiment 1's ITRS runs as its reward-sensitive
    curve). Labels found here are not run again, so parts run in parallel processes
    combine into one table and figure.
    """
    runs: dict = {}
    for item in (args.from_json or '').split(','):
        if not item:
            continue
        path, _, rename = item.partition(':')
        got = load_runs(path)
        if rename:
            src, _, dst = rename.partition('=')
            if src not in got:
                raise SystemExit(f'--from-json {item!r}: {path} has no runs labelled {src!r} '
                                 f'(it has {sorted(got)})')
            got = {dst or src: got[src]}
        runs.update(got)
    return runs


def missing(variants: Sequence[Variant], runs: dict) -> list[Variant]:
    """Return the variants whose runs are not already in ``runs``."""
    return [v for v in variants if v.label not in runs]


def save_figure(fig, path: str) -> None:
    fig.tight_layout()
    fig.savefig(path)
    import matplotlib.pyplot as plt
    plt.close(fig)


def make_dev_table(path: str, n_episodes: int, length: int, seed: int) -> None:
    """Write the seeded random oracle table into a new store (development only)."""
    from sim_bridge.random_table import random_oracle_table
    if os.path.exists(path):
        raise SystemExit(f'{path} exists')
    table = random_oracle_table(n_episodes=n_episodes, length=length, n_actions=2, dim=65,
                                seed=seed)
    with Store(path) as st:
        table.to_store(st)
        st.set_meta('dataset', {'development': True, 'generator': 'sim_bridge.random_table',
                                'n_episodes': n_episodes, 'length': length, 'seed': seed})
    print(f'{path}: {table.n_states} states, {n_episodes} trailers of {length}, '
          f'{table.n_actions} actions, random development table')


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description='Write a development oracle table.')
    ap.add_argument('--make-dev-table', required=True, metavar='PATH')
    ap.add_argument('--episodes', type=int, default=40)
    ap.add_argument('--length', type=int, default=30)
    ap.add_argument('--seed', type=int, default=0)
    a = ap.parse_args(argv)
    make_dev_table(a.make_dev_table, a.episodes, a.length, a.seed)
    return 0


if __name__ == '__main__':
    sys.exit(main())
