r"""
One physics run per state, offline: which action to run, and which learner to fit.

Every training state of a fold of ``data/standard.sqlite`` has every action's reward
recorded, so a sampling rule can be replayed without the trainer: the states come in
the trainer's order (``--order stream``: the replay's episodes by the seed, each
trailer's states in sequence, each state once) or in a seeded random order
(``--order random``), each gets exactly one action by the rule (one run), and at each
budget the default learner (``fair_count.checkpoint_fit`` with ``ITRSConfig()``, the
given ``--coupling`` of its ridge reward model: ``policy_coupling``) is fitted on what
was run and scored on the fold's held-out trailers (reward % of the oracle). This
isolates the choice of action and the learner from NUSE and the tree partition; the
loop's figures, the ones that count, come from ``bench.fair_count``.

Rules: 'least' (the action run least so far: the 'one' rule on a single leaf),
'random', 'plausible' (``itrs_ros.core.itrs.sampling.plausible_action``, every action
a candidate), 'value' (the knowledge gradient of the ridge posterior: the action whose
reward at x is expected to raise most the mean, over the states run so far, of the
best predicted reward; :func:`value_action`). 'full' is the reference: every action
of the first budget / n states (Naive's data at the same runs), and ``--states`` adds
every action of the first k states (Naive at 4 k runs). 'best' is another reference,
not a method: each state's run on its best recorded action, which no rule can know
before the run. 'used' is a third: the least run action among those the fold's
all-data policy ever chooses on the training states (:func:`used_actions`), an
oracle's knowledge of which actions the decision is between, which a rule would have
to learn.
``--complete-fill`` scores each rule's data a second time with its
missing rewards filled in by the ridge model fitted on the same states' complete
rewards (row '<rule>+complete_fill'): a reference too, which says how much of the gap
to complete data a better estimate of the linear reward model would close.
``--term-penalties U,D,G`` scores each one-run rule's data a second time (row
'<rule>+terms') with the policy deciding on the sum of three reward models, one per
term of R (``sim_bridge.outcome.reward_terms``: unload, drop, damage), each with its
own ridge penalty (:func:`term_predictions`); a run records the three counts, so
this is what the same runs give when each term is shrunk by its own predictability.

Set rules bound what rejection could give, and are no methods either: each state
runs every action of an oracle's set (:data:`SET_RULES`), one run each, so a budget
covers fewer states. ``--censored`` scores each a second time with the rejected
rewards filled in as judged worse than the state's best (:func:`censored_fill`):
rejection that passes its judgement on to the learner.

``--pool K`` runs the states another way: K trailers are in flight, and each step
runs the current state of the one ``--pick`` chooses (:class:`TrailerPool`); a state's
features cost no run, so the choice is free. 'random' (the control: interleaving
alone), 'margin' (the smallest standardised gap between the reward model's two best
predictions at x), 'rare' (the state whose predicted best action is the rarest
predicted best in D), 'oracle' (the same with the fold's all-data model's labels: a
reference). A trailer not chosen for ``--pool-age`` steps is dropped by a reset and the
stream's next trailer takes its place.

``--chosen`` counts, per rule and budget, the fits whose policy chooses each action on
the held-out states, with the mean reward of those that do and those that do not:
where a rule's data lead the policy to an action complete data never choose.

Example::

    python -m bench.one_per_state --rules least,plausible --coupling 0,0.9 --seeds 10

No ROS imports.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import math
from multiprocessing import get_context
import sys
import time

from bench import experiments_common as ec
from bench.fair_count import add_split_args, checkpoint_fit, chosen_actions, fold_splits
from itrs_ros.core.imputation import ridge_fill, RidgeRewards
from itrs_ros.core.itrs import ITRSConfig, policy_config
from itrs_ros.core.itrs.sampling import plausible_action, PLAUSIBLE_MIN_ROWS
from itrs_ros.core.itrs.trainer import episode_seed, reward_model, train_model
import numpy as np
from sim_bridge.outcome import reward_terms
from sim_bridge.replay import OracleTable, ReplaySimulator

RULES = ('least', 'random', 'plausible', 'value', 'best', 'used', 'full')
# Rejection with an oracle's sets: each state runs every action a rejector that knew
# more than any method would keep. 'keptW': the fold's all-data reward model keeps a
# at x while its prediction + W sd reaches the best's prediction - W sd; 'withinT':
# the recorded rewards within T of the state's best. Value: (source, W or T).
SET_RULES = {'kept1': ('model', 1.0), 'kept2': ('model', 2.0),
             'within05': ('truth', 0.05), 'within10': ('truth', 0.10)}


_erfc = np.vectorize(math.erfc)


def value_action(model: RidgeRewards, x: np.ndarray, X_ref: np.ndarray) -> int:
    """Return the action of largest knowledge gradient at x over the reference states."""
    return int(np.argmax(knowledge_gradient(model, x, X_ref)))


def knowledge_gradient(model: RidgeRewards, x: np.ndarray, X_ref: np.ndarray) -> np.ndarray:
    """
    Return each action's expected gain from observing its reward at x (n,).

    Observing a's reward at x moves a's prediction at each reference state i by c_i Z,
    Z ~ N(0, 1), c_i = cov_i(a, x) / sqrt(sigma_a^2 + var_a(x)) (the ridge posterior);
    its value is mean_i E[max(m_i, mu_ia + c_i Z)] - max_b mu_ib, m_i the best other
    action's prediction at i, in closed form: m + (mu - m) Phi(d) + c phi(d).
    """
    mu = model.predict(X_ref)
    best = mu.max(axis=1)
    cov = model.predict_cov(X_ref, x)
    spread = model.noise_variances() + model.predict_sd(x)[0] ** 2
    values = []
    for a in range(mu.shape[1]):
        c = np.maximum(np.abs(cov[:, a]) / np.sqrt(spread[a]), 1e-12)
        m = np.delete(mu, a, axis=1).max(axis=1)
        d = (mu[:, a] - m) / c
        gain = (m + (mu[:, a] - m) * 0.5 * _erfc(-d / math.sqrt(2.0))
                + c * np.exp(-0.5 * d * d) / math.sqrt(2.0 * math.pi))
        values.append(float(np.mean(gain - best)))
    return np.asarray(values)


def used_actions(X: np.ndarray, R: np.ndarray, cfg: ITRSConfig) -> list[int]:
    """Return the actions the policy fitted on complete (X, R) chooses on some row of X."""
    return chosen_actions(train_model(X, R, policy_config(cfg)), X)


def term_predictions(X: np.ndarray, terms: list[np.ndarray], cfg: ITRSConfig,
                     penalties: tuple[float, ...]) -> np.ndarray:
    """Return the sum of the per-term reward models' predictions at X, clipped to [0, 1]."""
    pcfg = policy_config(cfg)
    total = sum(reward_model(X, T, dataclasses.replace(pcfg, ridge_lam=float(lam))).predict(X)
                for T, lam in zip(terms, penalties))
    return np.clip(total, 0.0, 1.0)


def paired_gain(results: list[dict], a: str, b: str, runs: int) -> list[float]:
    """Return rule a's reward minus rule b's, per (coupling, fold, seed), at ``runs``."""
    key = ('coupling', 'fold', 'seed')
    base = {tuple(p[k] for k in key): p['reward_pct'] for p in results
            if p['rule'] == b and p['runs'] == runs}
    return [p['reward_pct'] - base[tuple(p[k] for k in key)] for p in results
            if p['rule'] == a and p['runs'] == runs]


def _least_run(counts: np.ndarray, actions) -> int:
    """Return the action of ``actions`` run least so far, the lowest index on ties."""
    return min(actions, key=lambda a: (counts[a], a))


def _choose(rule: str, x: np.ndarray, X: np.ndarray, R: np.ndarray, counts: np.ndarray,
            rng: np.random.Generator, cfg: ITRSConfig, truth: np.ndarray,
            allowed: list[int] | None = None) -> int:
    n = R.shape[1]
    if rule == 'used':
        return _least_run(counts, allowed)
    if rule == 'best':
        return int(np.argmax(truth))
    if rule == 'random':
        return int(rng.integers(n))
    model = (reward_model(X, R, cfg)
             if rule in ('value', 'plausible') and X.shape[0] else None)
    if rule == 'value' and model is not None:
        if np.min(model.n_observed) >= PLAUSIBLE_MIN_ROWS:
            return value_action(model, x, X)
    if rule == 'plausible' and model is not None:
        a = plausible_action(model, x, list(range(n)), (), cfg.plausible_width)
        if a is not None:
            return a
    return _least_run(counts, range(n))


def oracle_set(rule: str, mu: np.ndarray, sd: np.ndarray, truth: np.ndarray) -> list[int]:
    """Return the actions a set rule keeps at one state, the most promising first."""
    source, width = SET_RULES[rule]
    if source == 'model':
        best = int(np.argmax(mu))
        keep = mu + width * sd >= mu[best] - width * sd[best]
        score = mu
    else:
        keep = truth >= np.max(truth) - width
        score = truth
    return [int(a) for a in np.argsort(-score, kind='stable') if keep[a]]


def censored_fill(X: np.ndarray, R: np.ndarray, rejected: np.ndarray, cfg: ITRSConfig,
                  margin: float) -> np.ndarray:
    """
    Return R with each rejected reward filled in as judged worse than the state's best.

    A rejected action at x is known to be worse than what was run there, by ``margin``
    at least; the reward model fitted on the runs alone does not know it, and predicts
    an action high where it was never run because it loses. The fill is the model's
    prediction capped at the state's best observed reward minus the margin: a
    censored observation taken at its bound where the model exceeds it.
    """
    pred = ridge_fill(X, R, cfg.ridge_lam, model=reward_model(X, R, policy_config(cfg)))
    cap = np.where(np.isnan(R), -np.inf, R).max(axis=1, keepdims=True) - margin
    out = R.copy()
    fill = rejected & np.isnan(R) & np.isfinite(cap)
    out[fill] = np.minimum(pred, cap)[fill]
    return out


def stream_order(table: OracleTable, seed: int, limit: int, per_visit: int = 0) -> np.ndarray:
    """
    Return the first ``limit`` rows the trainer meets (seed's episodes), each once.

    With ``per_visit`` = m > 0 a visit to a trailer ends, by a reset (no run), once it
    has met m states not met before: more trailers for the same runs, fewer of the
    states late in each; a trailer drawn again goes on past the states it has shown.
    """
    if per_visit < 0:
        raise ValueError(f'per_visit must be >= 0, got {per_visit}')
    sim = ReplaySimulator(table)
    row_of = {int(s): i for i, s in enumerate(table.state_ids.tolist())}
    seen: dict[int, None] = {}
    sim.reset(episode_seed(seed, 0))
    episode, states, new = 0, min(limit, ec.complete_rows(table).size), 0
    while len(seen) < states and episode < 100 * states:
        if sim.done or (per_visit and new >= per_visit):
            episode, new = episode + 1, 0
            sim.reset(episode_seed(seed, episode))
            continue
        row = row_of[sim.state_id]
        if row not in seen:
            seen[row] = None
            new += 1
        sim.simulate(sim.state_id, 0, commit=True)
    return np.fromiter(seen, dtype=np.int64)


PICKS = ('random', 'margin', 'rare', 'oracle')


class TrailerPool:
    """
    K trailers of the stream in flight: the current state of each is a candidate.

    The trailers come in the trainer's draw order (the seed's episodes); one drawn
    again resumes past the states it has shown, and one already in flight is passed
    over. A trailer not chosen for ``max_age`` steps in a row leaves the pool.
    """

    def __init__(self, table: OracleTable, seed: int, size: int, max_age: int):
        self.rows = [r[:-1] for r in table.episodes()]      # without the terminal state
        self.shown = [0] * len(self.rows)
        self.size, self.max_age = size, max_age
        self.pool: list[list[int]] = []                      # [episode, steps not chosen]
        sim = ReplaySimulator(table)
        episode_of = {int(table.state_ids[r[0]]): e for e, r in enumerate(table.episodes())}
        self._draws = (episode_of[sim.reset(episode_seed(seed, d))] for d in itertools.count())

    def candidates(self) -> list[int]:
        """Return the rows of the trailers' current states (the pool refilled first)."""
        for _ in range(100 * len(self.rows)):
            if len(self.pool) >= self.size:
                break
            e = next(self._draws)
            if self.shown[e] < len(self.rows[e]) and all(p[0] != e for p in self.pool):
                self.pool.append([e, 0])
        return [int(self.rows[e][self.shown[e]]) for e, _ in self.pool]

    def advance(self, j: int) -> None:
        """Move the j-th candidate's trailer on, once its state was run; the others wait."""
        chosen = self.pool[j][0]
        self.shown[chosen] += 1
        for p in self.pool:
            p[1] = 0 if p[0] == chosen else p[1] + 1
        self.pool = [p for p in self.pool
                     if self.shown[p[0]] < len(self.rows[p[0]]) and p[1] <= self.max_age]


def pick_state(pick: str, cands: list[int], Xa: np.ndarray, X: np.ndarray, R: np.ndarray,
               cfg: ITRSConfig, rng: np.random.Generator, labels: np.ndarray | None,
               label_counts: np.ndarray) -> int:
    """Return the index in ``cands`` of the state to run next (``--pick``)."""
    if pick == 'random':
        return int(rng.integers(len(cands)))
    if pick == 'oracle':
        return int(np.argmin(label_counts[labels[cands]]))
    model = reward_model(X, R, cfg) if X.shape[0] else None
    if model is None or np.min(model.n_observed) < PLAUSIBLE_MIN_ROWS:
        return 0
    mu, sd = model.predict(Xa[cands]), model.predict_sd(Xa[cands])
    if pick == 'margin':
        top = np.argsort(-mu, axis=1)[:, :2]
        at = np.arange(len(cands))
        gap = mu[at, top[:, 0]] - mu[at, top[:, 1]]
        return int(np.argmin(gap / np.hypot(sd[at, top[:, 0]], sd[at, top[:, 1]])))
    predicted = np.bincount(np.argmax(model.predict(X), axis=1), minlength=R.shape[1])
    return int(np.argmin(predicted[np.argmax(mu, axis=1)]))


def one_run(job: dict) -> list[dict]:
    """Run one (rule, coupling, fold, seed) and score it at every budget."""
    ec.limit_threads()
    split = job['split']
    n = split.train.n_actions
    if job['order'] == 'stream':
        order = stream_order(split.train, job['seed'], max(job['budgets'] + job['states']),
                             job['per_visit'])
    else:
        order = np.random.default_rng([job['seed'], 0x0E5]).permutation(
            ec.complete_rows(split.train))
    Xa = split.train.features.astype(float)
    Ra = split.train.reward.astype(float)
    Ta = (reward_terms(split.train.boxes_unloaded, split.train.boxes_dropped, split.train.damage)
          if job['terms'] else ())
    cfg = dataclasses.replace(ITRSConfig(), seed=job['seed'], policy_coupling=job['coupling'],
                              plausible_width=job['width'], ridge_mirror=job['mirror'],
                              policy_row_prior=job['row_prior'])
    out = []

    def scored(X, R, runs, rule=job['rule'], decide=None):
        pct, chosen = checkpoint_fit(X, R, cfg, split.X_test, split.R_test, decide)
        out.append({**{k: job[k] for k in ('coupling', 'fold', 'seed')},
                    'rule': rule, 'runs': runs, 'states': X.shape[0], 'reward_pct': pct,
                    'chosen': chosen})

    if job['rule'] == 'full':
        for b in job['budgets']:
            i = order[:max(1, b // n)]
            scored(Xa[i], Ra[i], b)
        for k in job['states']:
            i = order[:k]
            scored(Xa[i], Ra[i], f'{k} states')
        return out
    if job['rule'] in SET_RULES:
        set_run(job, order, Xa, Ra, cfg, scored)
        return out
    rng = np.random.default_rng([job['seed'], 0x5A])
    allowed = None
    if job['rule'] == 'used':
        rows = ec.complete_rows(split.train)
        allowed = used_actions(Xa[rows], Ra[rows], cfg)
    X = np.zeros((0, Xa.shape[1]))
    R = np.zeros((0, n))
    T = [np.zeros((0, n)) for _ in Ta]
    counts = np.zeros(n)
    pool = labels = None
    if job['pool']:
        pool = TrailerPool(split.train, job['seed'], job['pool'], job['pool_age'])
        order = range(max(job['budgets']))
        if job['pick'] == 'oracle':
            rows = ec.complete_rows(split.train)
            labels = np.argmax(reward_model(Xa[rows], Ra[rows], cfg).predict(Xa), axis=1)
    label_counts = np.zeros(n)
    for t, i in enumerate(order[:max(job['budgets'])]):
        if pool is not None:
            cands = pool.candidates()
            j = pick_state(job['pick'], cands, Xa, X, R, cfg, rng, labels, label_counts)
            i = cands[j]
            pool.advance(j)
            if labels is not None:
                label_counts[labels[i]] += 1
        a = _choose(job['rule'], Xa[i], X, R, counts, rng, cfg, Ra[i], allowed)
        row = np.full(n, np.nan)
        row[a] = Ra[i, a]
        X, R = np.vstack([X, Xa[i]]), np.vstack([R, row])
        T = [np.vstack([Tk, np.where(np.isnan(row), np.nan, Tak[i])]) for Tk, Tak in zip(T, Ta)]
        counts[a] += 1
        if t + 1 in job['budgets']:
            scored(X, R, t + 1)
            if job['complete_fill']:
                complete = reward_model(X, Ra[order[:t + 1]], policy_config(cfg))
                filled = np.where(np.isnan(R), np.clip(complete.predict(X), 0.0, 1.0), R)
                scored(X, filled, t + 1, job['rule'] + '+complete_fill')
            if job['terms']:
                scored(X, R, t + 1, job['rule'] + '+terms',
                       term_predictions(X, T, cfg, job['terms']))
    if allowed is not None:
        for p in out:
            p['actions'] = allowed
    return out


def set_run(job: dict, order: np.ndarray, Xa: np.ndarray, Ra: np.ndarray, cfg: ITRSConfig,
            scored) -> None:
    """Run every action of each state's oracle set, one run at a time, scoring at budgets."""
    source, width = SET_RULES[job['rule']]
    rows = ec.complete_rows(job['split'].train)
    oracle = reward_model(Xa[rows], Ra[rows], policy_config(cfg))
    mu, sd = oracle.predict(Xa), oracle.predict_sd(Xa)
    margin = width if source == 'truth' else 0.0
    n = Ra.shape[1]
    X, R, rejected = [], [], []
    runs, last = 0, max(job['budgets'])
    for i in order:
        keep = oracle_set(job['rule'], mu[i], sd[i], Ra[i])
        X.append(Xa[i])
        R.append(np.full(n, np.nan))
        rejected.append(np.isin(np.arange(n), keep, invert=True))
        for a in keep:
            R[-1][a] = Ra[i, a]
            runs += 1
            if runs in job['budgets']:
                Xs, Rs, rej = np.array(X), np.array(R), np.array(rejected)
                scored(Xs, Rs, runs)
                if job['censored']:
                    scored(Xs, censored_fill(Xs, Rs, rej, cfg, margin), runs,
                           job['rule'] + '+censored')
            if runs >= last:
                return


def main(argv=None) -> int:
    """Print the reward table of every rule and coupling."""
    ap = argparse.ArgumentParser(description=__doc__.strip().split('\n\n')[0])
    add_split_args(ap, workers=2)
    ap.add_argument('--rules', default='least,plausible,full')
    ap.add_argument('--coupling', default=f'0,{ITRSConfig().policy_coupling:g}',
                    help='comma-separated policy_coupling values of the learner (the rules '
                         'choose with ridge_coupling, as the loop does)')
    ap.add_argument('--order', choices=('stream', 'random'), default='stream')
    ap.add_argument('--per-visit', type=int, default=0,
                    help="stream order: a trailer's visit ends after this many new states "
                         '(0: the whole trailer, as the trainer)')
    ap.add_argument('--pool', type=int, default=0,
                    help='K > 0: K trailers in flight, the state run next chosen by --pick')
    ap.add_argument('--pick', choices=PICKS, default='random')
    ap.add_argument('--pool-age', type=int, default=16,
                    help='--pool: a trailer not chosen for this many steps leaves the pool')
    ap.add_argument('--width', type=float, default=ITRSConfig().plausible_width)
    ap.add_argument('--budgets', default='150,261,400')
    ap.add_argument('--states', default='261', help="'full' also at these state counts")
    ap.add_argument('--no-mirror', action='store_true',
                    help='the reward model without the left-right mirror (ridge_mirror off)')
    ap.add_argument('--row-prior', type=float, default=ITRSConfig().policy_row_prior,
                    help="the scored policy's fill: the shared part per depth row "
                         '(policy_row_prior; the rules choose with ridge_row_prior)')
    ap.add_argument('--complete-fill', action='store_true',
                    help="also score each one-run rule's data filled by the complete-data "
                         'model')
    ap.add_argument('--term-penalties', default='',
                    help="U,D,G: also score each one-run rule's data with a reward model per "
                         "term of R, these ridge penalties (row '<rule>+terms')")
    ap.add_argument('--censored', action='store_true',
                    help='set rules: also score each with its rejected rewards filled in as '
                         "judged worse than the state's best (row '<rule>+censored')")
    ap.add_argument('--chosen', action='store_true',
                    help='print, per rule and budget, how many fits choose each action on '
                         'the held-out states')
    args = ap.parse_args(argv)
    rules = args.rules.split(',')
    if set(rules) - set(RULES) - set(SET_RULES):
        raise SystemExit(f'--rules: choose from {RULES + tuple(SET_RULES)}')
    if args.per_visit < 0:
        raise SystemExit('--per-visit: must be >= 0')
    if args.pool < 0 or args.pool_age < 0:
        raise SystemExit('--pool, --pool-age: must be >= 0')
    if args.pool and (args.order != 'stream' or args.per_visit
                      or set(rules) & ({'full'} | set(SET_RULES))):
        raise SystemExit('--pool: one-run rules in the stream order only, no --per-visit')
    budgets = sorted(int(b) for b in args.budgets.split(','))
    terms = tuple(float(v) for v in args.term_penalties.split(',') if v)
    if terms and (len(terms) != 3 or min(terms) <= 0):
        raise SystemExit('--term-penalties: three penalties > 0 (unload, drop, damage)')
    states = [int(k) for k in args.states.split(',') if k]
    splits = fold_splits(ec.load_table(args.table), args.folds, args.fold_seed)
    jobs = [{'rule': r, 'coupling': float(c), 'width': args.width, 'order': args.order,
             'per_visit': args.per_visit, 'pool': args.pool, 'pick': args.pick,
             'pool_age': args.pool_age,
             'fold': k, 'seed': s, 'complete_fill': args.complete_fill,
             'censored': args.censored, 'terms': terms,
             'mirror': not args.no_mirror, 'row_prior': args.row_prior,
             'split': splits[k], 'budgets': budgets, 'states': states}
            for r, c, k, s in itertools.product(rules, args.coupling.split(','),
                                                range(args.folds), range(args.seeds))]
    t0 = time.perf_counter()
    with get_context('fork').Pool(max(1, args.workers)) as pool:
        results = [p for ps in pool.imap_unordered(one_run, jobs) for p in ps]
    cols = budgets + [f'{k} states' for k in states]
    rows = []
    shown = rules + ([f'{r}+complete_fill' for r in rules if r != 'full' and r not in SET_RULES]
                     if args.complete_fill else [])
    shown += [f'{r}+censored' for r in rules if r in SET_RULES] if args.censored else []
    shown += [f'{r}+terms' for r in rules if r != 'full' and r not in SET_RULES] if terms else []
    for r, c in itertools.product(shown, sorted({j['coupling'] for j in jobs})):
        cells = []
        for b in cols:
            v = [p['reward_pct'] for p in results
                 if p['rule'] == r and p['coupling'] == c and p['runs'] == b]
            cells.append(ec.fmt_ci(*ec.mean_ci(v), digits=2) if v else '')
        if r != 'full':
            cells[len(budgets):] = [''] * len(states)
        rows.append([r, f'{c:g}'] + cells)
    print(f'# {args.folds} folds (fold seed {args.fold_seed}) x {args.seeds} seeds, '
          f'{args.order} order'
          + (f' ({args.per_visit} new states a visit)' if args.per_visit else '')
          + (f' ({args.pool} trailers in flight, {args.pick}, dropped after '
             f'{args.pool_age} steps)' if args.pool else '')
          + f', width {args.width:g}, mirror {"off" if args.no_mirror else "on"}, '
          f'row prior {args.row_prior:g}, '
          f'{time.perf_counter() - t0:.0f} s')
    header = [f'{b} runs' if isinstance(b, int) else f'full, {b}' for b in cols]
    print(ec.markdown_table(['rule', 'coupling'] + header, rows))
    for r in (r for r in rules if terms and r != 'full' and r not in SET_RULES):
        print(f'# {r}+terms against {r}, paired: ' + ', '.join(
            f'{b} runs ' + ec.fmt_ci(*ec.mean_ci(paired_gain(results, r + '+terms', r, b)),
                                     digits=2) for b in budgets))
    names = splits[0].train.action_names
    if args.chosen:
        for r, c in itertools.product(shown, sorted({j['coupling'] for j in jobs})):
            chosen = {b: [(p['chosen'], p['reward_pct']) for p in results
                          if p['rule'] == r and p['coupling'] == c and p['runs'] == b]
                      for b in budgets}
            print(ec.chosen_line(f'{r} (coupling {c:g})', chosen, names))
    if 'used' in rules:
        used = {p['fold']: p['actions'] for p in results if 'actions' in p}
        print('# used: ' + '; '.join(f'fold {k} ' + ', '.join(names[a] for a in used[k])
                                     for k in sorted(used)))
    for r in (r for r in rules if r in SET_RULES):
        met = [np.mean([p['states'] for p in results if p['rule'] == r and p['runs'] == b])
               for b in budgets]
        print(f'# {r}: ' + ', '.join(f'{m:.0f} states at {b} runs ({b / m:.2f} a state)'
                                     for m, b in zip(met, budgets)))
    return 0


if __name__ == '__main__':
    sys.exit(main())
