r"""
Physics runs against test reward, counted outside the trainer (issue #12's protocol).

Every method replays the training trailers of ``data/standard.sqlite`` through
:class:`CountingSimulator`, a wrapper around ``ReplaySimulator`` that counts each first
run of a (state, action) pair, trial or commit (a commit of an action already run on
that state reuses the run and is free). That count, not the trainer's, is the x axis.
The trainer's own ``Counters.physics_runs`` is checked against it on every run.

Protocol:

- ``--folds`` K folds by trailer (a seeded permutation of the trailers, fold k holds
  out every K-th one) x ``--seeds`` stream seeds; every interval is a 95 % Student-t
  interval over all K x seeds runs.
- Every method is scored at the same physics-run checkpoints (``--budgets``): the run
  stops exactly there (never beyond), a model (encoder and tree) is fitted on the data
  collected so far with the same settings for every method (``ITRSConfig()``'s
  learner, or ``--learner``'s), and it is scored on the fold's held-out trailers
  (reward % of the oracle). The run then goes on.
- A level is *reached* at the first checkpoint from which the mean reward over all
  runs stays at or above it at every later checkpoint (the same criterion for every
  method).
- The ceiling of a fold is the same model fitted on every training state with every
  action.
- Each checkpoint also records the actions its policy chooses on the held-out states;
  a line per variant counts the fits that choose each action, with their mean reward.

Targets (issue #12), printed as PASS / FAIL with their margins:

1. the default ITRS reaches Naive's mean reward at 1044 runs with <= 25 % of 1044 runs;
2. at every checkpoint from 150 to 1044 the default ITRS's mean >= Naive's;
3. at 3000 runs the default ITRS is within 0.3 points of the mean ceiling.

Example (the results page gives the exact commands and their wall times)::

    nice -n 10 python -m bench.fair_count --table data/standard.sqlite --folds 4 \
        --seeds 5 --variants naive,paper,default --json /tmp/fair.json

No ROS imports.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
from multiprocessing import get_context
import os
import sys
import tempfile
import time
from typing import Any, Optional, Sequence

from bench import experiments_common as ec
from itrs_ros.core.itrs import evaluate, ITRSConfig, policy_config, train_model, Trainer
from itrs_ros.core.store import Store
import numpy as np
from sim_bridge.replay import OracleTable, ReplaySimulator


BUDGETS = (150, 200, 261, 300, 400, 500, 600, 700, 800, 900, 1044)
TARGET_SHARE = 0.25          # target 1: <= 25 % of Naive's 1044 runs
CEILING_GAP = 0.3            # target 3: within 0.3 points of the ceiling


class CountingSimulator:
    """
    Count physics runs around a simulator: first runs of (state, action) pairs.

    Independent of the trainer's bookkeeping: it sees only the calls that reach the
    simulator, trial (commit=False) or commit alike.
    """

    def __init__(self, sim: Any) -> None:
        self._sim = sim
        self.pairs: set[tuple[int, int]] = set()
        self.calls = 0

    @property
    def runs(self) -> int:
        """Return the distinct (state, action) pairs simulated so far."""
        return len(self.pairs)

    @property
    def action_names(self):
        """Return the wrapped simulator's action names."""
        return self._sim.action_names

    @property
    def state_id(self) -> int:
        """Return the wrapped simulator's current state."""
        return self._sim.state_id

    @property
    def done(self) -> bool:
        """Return True when the wrapped simulator's episode has ended."""
        return self._sim.done

    def reset(self, seed: int) -> int:
        """Reset the wrapped simulator."""
        return self._sim.reset(seed)

    def observe(self) -> np.ndarray:
        """Observe the wrapped simulator's current state."""
        return self._sim.observe()

    def simulate(self, state_id: int, action: int, commit: bool = False):
        """Run the wrapped simulator and record the (state, action) pair."""
        self.calls += 1
        self.pairs.add((int(state_id), int(action)))
        return self._sim.simulate(state_id, action, commit=commit)


# --------------------------------------------------------------------- variants

def variant_config(name: str) -> tuple[str, ITRSConfig]:
    """
    Return (method, config) of a variant name.

    'naive' and 'random' are the paper's baselines; 'paper' is ITRSConfig.paper();
    'default' is ITRSConfig(); any other name is a comma-free list of
    field=value overrides of the default, joined by '+', e.g.
    'default+anneal=0+transition=best_observed'.
    """
    if name in ('naive', 'random'):
        return name, ITRSConfig.paper()
    parts = name.split('+')
    if parts[0] == 'paper':
        cfg = ITRSConfig.paper()
    elif parts[0] == 'default':
        cfg = ITRSConfig()
    else:
        raise SystemExit(f'unknown variant {name!r}')
    over = {}
    types = {f.name: f.type for f in dataclasses.fields(ITRSConfig)}
    for p in parts[1:]:
        k, _, v = p.partition('=')
        if k not in types:
            raise SystemExit(f'variant {name!r}: no config field {k!r}')
        default = getattr(cfg, k)
        if isinstance(default, bool):
            over[k] = v.lower() in ('1', 'true', 'yes')
        elif isinstance(default, int):
            over[k] = int(v)
        elif isinstance(default, float):
            over[k] = float(v)
        else:
            over[k] = v
    return 'itrs', dataclasses.replace(cfg, **over)


# --------------------------------------------------------------------- folds

def add_split_args(ap: argparse.ArgumentParser, workers: int = 1) -> None:
    """Add the table, its folds by trailer, the stream seeds and the worker processes."""
    ap.add_argument('--table', default=os.path.join(ec.ROOT, 'data', 'standard.sqlite'))
    ap.add_argument('--folds', type=int, default=4)
    ap.add_argument('--fold-seed', type=int, default=0)
    ap.add_argument('--seeds', type=int, default=5)
    ap.add_argument('--workers', type=int, default=workers)


def fold_splits(table: OracleTable, folds: int, fold_seed: int) -> list[ec.Split]:
    """K held-out splits by trailer: a seeded permutation, fold k every K-th trailer."""
    ids = np.unique(table.episode)
    if folds < 2 or folds > ids.size:
        raise SystemExit(f'--folds {folds}: need 2..{ids.size}')
    perm = np.random.default_rng([int(fold_seed), 0xF01D]).permutation(ids)
    out = []
    for k in range(folds):
        test = sorted(int(e) for e in perm[k::folds])
        train = [int(e) for e in ids if int(e) not in set(test)]
        test_table = ec.subset(table, test)
        rows = ec.complete_rows(test_table)
        out.append(ec.Split(train=ec.subset(table, train),
                            X_test=test_table.features[rows].astype(float),
                            R_test=test_table.reward[rows].astype(float),
                            train_episodes=train, test_episodes=test))
    return out


def checkpoint_reward(X: np.ndarray, R: np.ndarray, cfg: ITRSConfig, X_test: np.ndarray,
                      R_test: np.ndarray) -> float:
    """Fit the checkpoint model on (X, R) with the policy's settings; its held-out reward (%)."""
    return checkpoint_fit(X, R, cfg, X_test, R_test)[0]


def checkpoint_fit(X: np.ndarray, R: np.ndarray, cfg: ITRSConfig, X_test: np.ndarray,
                   R_test: np.ndarray, decide: Optional[np.ndarray] = None
                   ) -> tuple[float, list[int]]:
    """
    Return the checkpoint model's held-out reward (%) and the actions it chooses there.

    A given ``decide`` replaces the rewards the policy's tree decides on (``train_model``).
    """
    choices = train_model(X, R, policy_config(cfg), decide=decide).predict(X_test)
    return evaluate(lambda _: choices, X_test, R_test).reward_pct, distinct_actions(choices)


def chosen_actions(model: Any, X: np.ndarray) -> list[int]:
    """Return the actions a fitted model (``TrainedModel``) chooses on some row of X."""
    return distinct_actions(model.predict(X))


def distinct_actions(choices: np.ndarray) -> list[int]:
    """Return the distinct actions among per-state choices, ascending."""
    return [int(a) for a in np.unique(choices)]


def ceiling(split: ec.Split, cfg: ITRSConfig) -> float:
    """Score of the model fitted on every training state with every action."""
    rows = ec.complete_rows(split.train)
    return checkpoint_reward(split.train.features[rows].astype(float),
                             split.train.reward[rows].astype(float), cfg, split.X_test,
                             split.R_test)


DUMP_SLASH = '%2F'


def dump_path(folder: str, variant: str, fold_seed: int, fold: int, seed: int) -> str:
    """Return the file of one run's D at its checkpoints (``--dump``)."""
    name = variant.replace('/', DUMP_SLASH)     # a pair 'a/b' in a variant is no subfolder
    return os.path.join(folder, f'{name}_fs{int(fold_seed)}_k{int(fold)}_s{int(seed)}.npz')


def one_run(job: dict) -> dict:
    """Train one (variant, fold, seed) and score it at every checkpoint."""
    ec.limit_threads()
    split: ec.Split = job['split']
    method, cfg = variant_config(job['variant'])
    seed = int(job['seed'])
    budgets = sorted(int(b) for b in job['budgets'])
    n_states = int(ec.complete_rows(split.train).size)
    cfg = dataclasses.replace(cfg, seed=seed, budget=budgets[0],
                              max_iterations=int(job['max_states_factor'] * n_states))
    # The checkpoint model is fitted with the same settings for every method.
    score_cfg = dataclasses.replace(variant_config(job.get('learner', 'default'))[1],
                                    seed=seed)
    sim = CountingSimulator(ReplaySimulator(split.train))
    t0 = time.perf_counter()
    points = []
    dumped = {}
    with tempfile.TemporaryDirectory(dir=job.get('workdir')) as tmp:
        with Store(os.path.join(tmp, 'run.sqlite')) as st:
            tr = Trainer(sim, st, cfg, method=method)
            for b in budgets:
                tr.config = dataclasses.replace(tr.config, budget=b)
                rep = tr.run(train_at_end=False)
                arrays = st.load_arrays(len(sim.action_names))
                if job.get('dump'):
                    dumped[f'X{b}'], dumped[f'R{b}'] = arrays.X, arrays.R
                pct, chosen = checkpoint_fit(arrays.X, arrays.R, score_cfg, split.X_test,
                                             split.R_test)
                points.append({
                    'budget': b, 'runs': sim.runs, 'trainer_runs': tr.counters.physics_runs,
                    'states': tr.counters.iterations, 'stopped': rep.stopped,
                    'stage': tr.counters.stage, 'reward_pct': pct, 'chosen': chosen})
    if job.get('dump'):
        np.savez(dump_path(job['dump'], job['variant'], job.get('fold_seed', 0), job['fold'],
                           seed), X_test=split.X_test, R_test=split.R_test, **dumped)
    ceil = ceiling(split, score_cfg) if job.get('ceiling') else math.nan
    return {'variant': job['variant'], 'fold': job['fold'], 'seed': seed, 'points': points,
            'ceiling': ceil, 'seconds': round(time.perf_counter() - t0, 1)}


# --------------------------------------------------------------------- summary

def summarise(results: list[dict], budgets: Sequence[int]) -> dict:
    """Per variant and checkpoint: mean and interval of reward and runs over all runs."""
    out: dict[str, Any] = {}
    for r in results:
        out.setdefault(r['variant'], []).append(r)
    summary = {}
    for v, rs in out.items():
        per = {}
        for k, b in enumerate(budgets):
            per[b] = {'reward': ec.mean_ci([r['points'][k]['reward_pct'] for r in rs]),
                      'runs': ec.mean_ci([r['points'][k]['runs'] for r in rs]),
                      'n': len(rs)}
        summary[v] = per
    return summary


def reached(per: dict, budgets: Sequence[int], level: float) -> Optional[int]:
    """First checkpoint from which the mean reward stays >= level (None: never)."""
    first = None
    for b in budgets:
        if per[b]['reward'][0] >= level - 1e-9:
            if first is None:
                first = b
        else:
            first = None
    return first


def targets(summary: dict, results: list[dict], budgets: Sequence[int],
            default: str = 'default') -> list[str]:
    """Return the target lines (PASS / FAIL and margin)."""
    lines = []
    ceiling_line = ceiling_target(summary, results, default)
    if 'naive' not in summary or default not in summary:
        return ['targets 1 and 2 need the naive and default variants'] + ceiling_line
    nv, it = summary['naive'], summary[default]
    if 1044 in nv:
        level = nv[1044]['reward'][0]
        at = reached(it, budgets, level)
        limit = TARGET_SHARE * 1044
        if at is None:
            best = max(it[b]['reward'][0] for b in budgets)
            lines.append(f"target 1 FAIL: {default} never holds Naive's 1044-run reward "
                         f'{level:.2f} % (best mean {best:.2f} %)')
        else:
            runs = it[at]['runs'][0]
            lines.append(f'target 1 {"PASS" if runs <= limit else "FAIL"}: {default} holds '
                         f"Naive's 1044-run reward {level:.2f} % from checkpoint {at} "
                         f'({runs:.0f} runs = {100 * runs / 1044:.1f} % of 1044; target '
                         f'<= {100 * TARGET_SHARE:.0f} %)')
    low = [b for b in budgets if 150 <= b <= 1044]
    if not low:
        return lines + ['target 2 needs checkpoints from 150 to 1044 runs'] + ceiling_line
    diffs = {b: it[b]['reward'][0] - nv[b]['reward'][0] for b in low}
    line = paired_line(results, budgets, default, 'naive', low)
    if line:
        lines.append(line)
    worst = min(diffs, key=diffs.get)
    lines.append(f'target 2 {"PASS" if diffs[worst] >= 0 else "FAIL"}: worst mean difference '
                 f'{default} - naive {diffs[worst]:+.2f} points at {worst} runs; '
                 + ', '.join(f'{b}: {d:+.2f}' for b, d in diffs.items()))
    return lines + ceiling_line


def paired_line(results: list[dict], budgets: Sequence[int], a: str, b: str,
                at: Optional[Sequence[int]] = None) -> str:
    """Return the line of a - b paired by (fold, seed) at each checkpoint, '' if no pair."""
    by = {(r['variant'], r['fold'], r['seed']): r for r in results}
    pairs = [(by[k], by[(b,) + k[1:]]) for k in by if k[0] == a and (b,) + k[1:] in by]
    if not pairs:
        return ''
    diff = {c: ec.mean_ci([x['points'][budgets.index(c)]['reward_pct']
                           - y['points'][budgets.index(c)]['reward_pct'] for x, y in pairs])
            for c in (budgets if at is None else at)}
    return (f'paired difference {a} - {b} (same fold and seed, {len(pairs)} pairs), mean ± '
            '95 %: ' + ', '.join(f'{c}: {m:+.2f} ± {h:.2f}' for c, (m, h) in diff.items()))


def other_pairs(results: list[dict], budgets: Sequence[int],
                default: str = 'default') -> list[str]:
    """Return each further variant paired against the default and against Naive."""
    lines = []
    for v in dict.fromkeys(r['variant'] for r in results):
        if v not in (default, 'naive'):
            lines += [x for x in (paired_line(results, budgets, v, default),
                                  paired_line(results, budgets, v, 'naive')) if x]
    return lines


def ceiling_target(summary: dict, results: list[dict], default: str = 'default') -> list[str]:
    """Return target 3's line: the default at 3000 runs against the all-data ceiling."""
    mine = [r for r in results if r['variant'] == default
            and not math.isnan(r.get('ceiling', math.nan))]
    if default not in summary or 3000 not in summary[default] or not mine:
        return []
    it = summary[default][3000]
    ceil = ec.mean_ci([r['ceiling'] for r in mine])
    gap = ceil[0] - it['reward'][0]
    at = [[p for p in r['points'] if p['budget'] == 3000][0]['reward_pct'] - r['ceiling']
          for r in mine]
    return [f'target 3 {"PASS" if gap <= CEILING_GAP else "FAIL"}: {default} at 3000 runs '
            f'{it["reward"][0]:.2f} % ({it["runs"][0]:.0f} runs), ceiling {ceil[0]:.2f} ± '
            f'{ceil[1]:.2f} %, gap {gap:+.2f} points (target <= {CEILING_GAP}); paired '
            '3000 - ceiling {:+.2f} ± {:.2f}'.format(*ec.mean_ci(at))]


def levels_table(summary: dict, budgets: Sequence[int],
                 levels: Sequence[float] = (92.0, 93.0, 93.5, 94.0, 94.5, 95.0)) -> str:
    """
    Return experiment 2 on runs: physics runs at which each level is reached.

    A level is reached at the first checkpoint from which the mean reward stays at or
    above it (:func:`reached`); the runs are the mean runs spent there.
    """
    head = ['level (% of the oracle)'] + list(summary)
    rows = []
    for lv in levels:
        row = [f'{lv:.1f}']
        for per in summary.values():
            at = reached(per, budgets, lv)
            row.append('not held' if at is None else f'{per[at]["runs"][0]:.0f} (at {at})')
        rows.append(row)
    return ('**Physics runs to reach a level** (mean reward held from that checkpoint on)\n\n'
            + ec.markdown_table(head, rows))


def tables(summary: dict, budgets: Sequence[int]) -> str:
    """Return the markdown tables of reward and physics runs."""
    rows_r, rows_n = [], []
    for v, per in summary.items():
        label = f'{v} ({per[budgets[0]]["n"]} runs)'
        rows_r.append([label] + [ec.fmt_ci(*per[b]['reward'], digits=2) for b in budgets])
        rows_n.append([label] + [ec.fmt_ci(*per[b]['runs'], digits=0) for b in budgets])
    head = ['variant'] + [str(b) for b in budgets]
    return ('**Test reward (% of the oracle)** at each physics-run checkpoint, mean ± 95 % '
            'interval over the runs (folds x seeds)\n\n' + ec.markdown_table(head, rows_r)
            + '\n\n**Physics runs spent** (counted by the wrapper)\n\n'
            + ec.markdown_table(head, rows_n) + '\n\n' + levels_table(summary, budgets))


def plot(summary: dict, budgets: Sequence[int], path: str) -> None:
    """Write reward against physics runs, one curve per variant with its interval."""
    plt = ec.plot_style()
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    for v, per in summary.items():
        x = [per[b]['runs'][0] for b in budgets]
        m = np.array([per[b]['reward'][0] for b in budgets])
        h = np.array([per[b]['reward'][1] for b in budgets])
        ax.plot(x, m, marker='o', ms=3, label=f'{v} ({per[budgets[0]]["n"]} runs)')
        ax.fill_between(x, m - h, m + h, alpha=0.15)
    ax.set_xscale('log')
    ax.set_xlabel('physics runs (counted outside the trainer)')
    ax.set_ylabel('test reward (% of the oracle)')
    ax.legend(fontsize=8)
    ec.save_figure(fig, path)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.strip().split('\n\n')[0],
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    add_split_args(ap)
    ap.add_argument('--first-seed', type=int, default=0)
    ap.add_argument('--variants', default='naive,paper,default')
    ap.add_argument('--budgets', default=','.join(map(str, BUDGETS)))
    ap.add_argument('--learner', default='default',
                    help='variant whose learner fits every checkpoint model (the same for '
                         'every method), e.g. default+ridge_coupling=0.9')
    ap.add_argument('--ceiling', action='store_true',
                    help='also fit the all-data ceiling of every (fold, seed)')
    ap.add_argument('--max-states-factor', type=float, default=4.0)
    ap.add_argument('--quick', action='store_true',
                    help='development: 2 folds x 1 seed, budgets up to 600')
    ap.add_argument('--json', default=None)
    ap.add_argument('--from-json', default=None,
                    help='comma-separated --json files whose runs are merged in (not rerun)')
    ap.add_argument('--workdir', default=None)
    ap.add_argument('--plot', default=None, help='reward against physics runs (PNG)')
    ap.add_argument('--dump', default=None,
                    help="folder: save each run's D at every checkpoint and its held-out "
                         'states (for bench.learner_replay)')
    args = ap.parse_args(argv)
    if args.quick:
        args.folds, args.seeds = 2, 1
        args.budgets = '150,261,400,600'
    ec.limit_threads()
    budgets = sorted(int(b) for b in args.budgets.split(','))
    table = ec.load_table(args.table)
    splits = fold_splits(table, args.folds, args.fold_seed)
    results: list[dict] = []
    for path in (args.from_json or '').split(','):
        if path:
            with open(path) as f:
                for r in json.load(f)['results']:
                    # A run scored at more checkpoints serves any subset of them.
                    at = {p['budget']: p for p in r['points']}
                    if set(budgets) <= set(at):
                        results.append(dict(r, points=[at[b] for b in budgets]))
    done = {(r['variant'], r['fold'], r['seed']) for r in results}
    jobs = [{'split': splits[k], 'fold': k, 'seed': s, 'variant': v, 'budgets': budgets,
             'max_states_factor': args.max_states_factor, 'workdir': args.workdir,
             'ceiling': args.ceiling, 'learner': args.learner, 'dump': args.dump,
             'fold_seed': args.fold_seed}
            for v in filter(None, args.variants.split(',')) for k in range(args.folds)
            for s in range(args.first_seed, args.first_seed + args.seeds)
            if (v, k, s) not in done]
    if args.dump:
        os.makedirs(args.dump, exist_ok=True)
    t0 = time.perf_counter()
    print(f'# {len(jobs)} runs, {args.workers} worker(s)', file=sys.stderr, flush=True)

    def save(partial: bool) -> None:
        if args.json:
            with open(args.json, 'w') as f:
                json.dump({'results': results, 'budgets': budgets, 'partial': partial,
                           'parameters': vars(args)}, f, indent=1, default=float)

    def log(r: dict) -> None:
        save(True)              # every finished run survives an interrupted invocation
        mismatch = [p['budget'] for p in r['points'] if p['runs'] != p['trainer_runs']]
        print(f'  {r["variant"]:>28s} fold {r["fold"]} seed {r["seed"]}: '
              + ' '.join(f'{p["runs"]}:{p["reward_pct"]:.1f}' for p in r['points'])
              + (f' COUNT MISMATCH at {mismatch}' if mismatch else '')
              + f' [{r["seconds"]} s, {time.perf_counter() - t0:.0f} s]',
              file=sys.stderr, flush=True)

    if args.workers > 1:
        with get_context('fork').Pool(args.workers) as pool:
            for r in pool.imap_unordered(one_run, jobs):
                results.append(r)
                log(r)
    else:
        for job in jobs:
            r = one_run(job)
            results.append(r)
            log(r)
    if not results:
        raise SystemExit('no runs')
    summary = summarise(results, budgets)
    md = tables(summary, budgets)
    lines = targets(summary, results, budgets) + other_pairs(results, budgets)
    mism = sum(p['runs'] != p['trainer_runs'] for r in results for p in r['points'])
    print(md)
    print()
    print(f'trainer count = wrapper count at {sum(len(r["points"]) for r in results) - mism} '
          f'of {sum(len(r["points"]) for r in results)} checkpoints')
    for line in lines:
        print(line)
    names = table.action_names
    for v in dict.fromkeys(r['variant'] for r in results):
        chosen = {b: [(p['chosen'], p['reward_pct']) for r in results if r['variant'] == v
                      for p in r['points'] if p['budget'] == b and 'chosen' in p]
                  for b in budgets}
        if any(chosen.values()):
            print(ec.chosen_line(v, chosen, names))
    if args.plot:
        plot(summary, budgets, args.plot)
    if args.json:
        with open(args.json, 'w') as f:
            json.dump({'results': results, 'budgets': budgets, 'targets': lines, 'markdown': md,
                       'parameters': vars(args),
                       'wall_seconds': round(time.perf_counter() - t0, 1)}, f, indent=1,
                      default=float)
    return 0


if __name__ == '__main__':
    sys.exit(main())
