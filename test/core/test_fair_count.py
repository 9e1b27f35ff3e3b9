"""Tests of the physics-run cost model: the trainer's count against an outside count."""

import dataclasses
import math
import os
from types import SimpleNamespace

from bench.experiments_common import chosen_line
from bench.fair_count import (checkpoint_fit, checkpoint_reward, CountingSimulator, fold_splits,
                              other_pairs, reached, summarise, targets, variant_config)
from itrs_ros.core.bandits import pac_samples
from itrs_ros.core.itrs import ITRSConfig, Trainer
from itrs_ros.core.itrs.trainer import stage_parameters
from itrs_ros.core.store import Store
import numpy as np
import pytest
from sim_bridge.random_table import random_oracle_table
from sim_bridge.replay import ReplaySimulator


def _config(**kw):
    base = {'binariser': 'thermometer', 'max_depth': 2, 'lam': 0.005, 'tree_time_limit': None,
            'stop_when_resolved': False, 'epsilon': 0.45, 'delta': 0.45}
    base.update(kw)
    return ITRSConfig.paper(**base)


# Every transition rule, both sampling rules and the annealed stop; the replay is
# longer than the table (max_iterations), so states are seen again.
CASES = [('naive', {}), ('random', {}), ('random', {'transition': 'policy'}),
         ('itrs', {}), ('itrs', {'transition': 'stream'}), ('itrs', {'transition': 'random'}),
         ('itrs', {'transition': 'policy'}),
         ('itrs', {'transition': 'explore', 'sample_rule': 'needy', 'anneal': 0.7})]


@pytest.mark.parametrize('method,over', CASES)
def test_trainer_counts_every_first_run_of_a_pair(tmp_path, method, over):
    table = random_oracle_table(n_episodes=4, length=12, n_actions=3, dim=6, seed=2)
    sim = CountingSimulator(ReplaySimulator(table))
    cfg = _config(max_iterations=3 * table.n_states, epsilon=0.9, delta=0.4, **over)
    with Store(os.path.join(tmp_path, 'c.sqlite')) as st:
        tr = Trainer(sim, st, cfg, method=method)
        for budget in (20, 45, 10_000):
            tr.config = dataclasses.replace(tr.config, budget=budget)
            tr.run()
            assert tr.counters.physics_runs == sim.runs <= budget
        # The replay went round its trailers more than once: pairs were asked again.
        assert tr.counters.iterations > table.n_states
        if over.get('transition') != 'stream':
            # Every run is one tuple of D: nothing is run twice, nothing run is lost.
            pairs = [(r.outcome.state_id, r.outcome.action) for r in st.outcomes()]
            assert len(pairs) == len(set(pairs)) == sim.runs


def test_a_stream_commit_is_a_physics_run_but_not_data(tmp_path):
    table = random_oracle_table(n_episodes=8, length=30, n_actions=2, dim=4, seed=5)
    sim = CountingSimulator(ReplaySimulator(table))
    cfg = _config(transition='stream', epsilon=0.9, delta=0.4)
    with Store(os.path.join(tmp_path, 's.sqlite')) as st:
        tr = Trainer(sim, st, cfg)
        tr.run(120)
        assert tr.counters.transition_sims > 0
        assert st.count_outcomes('transition') == 0
        assert sim.runs == tr.counters.physics_runs == st.count_outcomes(
            'selection') + tr.counters.transition_sims


def test_paper_config_is_the_earlier_default():
    p = ITRSConfig.paper()
    assert (p.epsilon, p.delta, p.bound, p.transition, p.sample_rule, p.anneal,
            p.stop_when_resolved) == (0.45, 0.45, 'paper', 'best_observed', 'kept', 0.0,
                                      True)
    assert ITRSConfig.paper(anneal=0.5).anneal == 0.5
    method, cfg = variant_config('paper+anneal=0.5+sample_rule=needy')
    assert method == 'itrs' and cfg.anneal == 0.5 and cfg.sample_rule == 'needy'
    assert cfg.epsilon == p.epsilon


def test_stage_parameters_spend_at_most_delta_after_stage_zero():
    cfg = ITRSConfig.paper(anneal=0.7)
    assert stage_parameters(cfg, 0) == (0.45, 0.45)
    later = [stage_parameters(cfg, k) for k in range(1, 2000)]
    assert sum(d for _e, d in later) <= 0.45 + 1e-12
    assert all(e2 < e1 for (e1, _), (e2, _) in zip(later, later[1:]))
    assert stage_parameters(ITRSConfig.paper(), 5) == (0.45, 0.45)


def test_needy_sampling_runs_only_kept_actions_short_of_their_samples(tmp_path):
    table = random_oracle_table(n_episodes=6, length=30, n_actions=3, dim=6, seed=1)
    cfg = _config(sample_rule='needy', transition='explore', epsilon=0.9, delta=0.4)
    tau = pac_samples(3, 0.9, 0.4)
    with Store(os.path.join(tmp_path, 'n.sqlite')) as st:
        rep = Trainer(ReplaySimulator(table), st, cfg).run(150)
    partial = 0
    for r in rep.history:
        if r.phase != 'itrs' or r.rejected:
            continue
        assert all(r.counts[a] < tau for a in r.simulated)
        assert set(r.simulated) <= set(r.kept)
        partial += len(r.simulated) < 3
    assert partial > 0        # the rule did leave some kept action out


def test_explore_commits_the_least_sampled_plausible_action(tmp_path):
    table = random_oracle_table(n_episodes=6, length=30, n_actions=3, dim=6, seed=3)
    cfg = _config(transition='explore', explore_margin=0.2, epsilon=0.9, delta=0.4)
    with Store(os.path.join(tmp_path, 'e.sqlite')) as st:
        rep = Trainer(ReplaySimulator(table), st, cfg).run(150)
    rejected = [r for r in rep.history if r.rejected and r.leaf_id >= 0]
    assert rejected
    for r in rejected:
        means = np.array([math.nan if m is None else m for m in r.means], dtype=float)
        best = np.nanmax(means)
        a = r.transition_action
        assert means[a] >= best - 0.2
        ok = [b for b in r.kept if means[b] >= best - 0.2]
        assert r.counts[a] == min(r.counts[b] for b in ok)


def test_annealing_goes_on_after_every_leaf_is_resolved(tmp_path):
    table = random_oracle_table(n_episodes=6, length=30, n_actions=2, dim=6, seed=4)
    runs = {}
    for anneal in (0.0, 0.7):
        cfg = _config(epsilon=0.9, delta=0.4, stop_when_resolved=True, anneal=anneal,
                      max_iterations=4 * table.n_states)
        sim = CountingSimulator(ReplaySimulator(table))
        with Store(os.path.join(tmp_path, f'a{anneal}.sqlite')) as st:
            tr = Trainer(sim, st, cfg)
            rep = tr.run()
        runs[anneal] = (rep.stopped, tr.counters.stage, sim.runs)
    assert runs[0.0][0] == 'resolved' and runs[0.0][1] == 0
    assert runs[0.7][0] == 'max_iterations' and runs[0.7][1] >= 1
    assert runs[0.7][2] > runs[0.0][2]


def test_folds_hold_out_every_trailer_once():
    table = random_oracle_table(n_episodes=10, length=5, n_actions=2, dim=3, seed=0)
    splits = fold_splits(table, 4, fold_seed=1)
    held = sorted(e for s in splits for e in s.test_episodes)
    assert held == list(range(10))
    for s in splits:
        assert not set(s.test_episodes) & set(s.train_episodes)


def test_a_checkpoint_names_the_actions_its_policy_chooses_and_the_fits_are_counted():
    rng = np.random.default_rng(3)
    X = rng.normal(size=(200, 3))
    # Action 2 is best where x0 > 0, action 0 elsewhere; 1 is never best.
    R = np.clip(np.c_[np.full(200, 0.6), np.full(200, 0.3), np.where(X[:, 0] > 0, 0.9, 0.1)]
                + 0.02 * rng.normal(size=(200, 3)), 0.0, 1.0)
    cfg = _config(binariser='reward_bits')
    pct, chosen = checkpoint_fit(X[:150], R[:150], cfg, X[150:], R[150:])
    assert chosen == [0, 2]
    assert pct == checkpoint_reward(X[:150], R[:150], cfg, X[150:], R[150:]) > 95
    line = chosen_line('d', {261: [([0, 2], 95.0), ([0], 93.0)], 150: [([1], 90.0)], 400: []},
                       ['a', 'b', 'c'])
    assert line.endswith('150 (1 fit): a 0 (- / 90.00), b 1 (90.00 / -), c 0 (- / 90.00); '
                         '261 (2 fits): a 2 (94.00 / -), b 0 (- / 94.00), c 1 (95.00 / 93.00)')
    assert line.startswith('# d, of the fits at each budget,') and '400' not in line
    line = chosen_line('d', {261: [([0, 2], 95.0), ([0], 93.0)], 150: [([1], 90.0), ([0], 92.0)]},
                       ['a', 'b', 'c'])
    assert line.startswith('# d, of 2 fits,') and '150: a 1 (92.00 / 90.00)' in line


def test_a_level_is_reached_only_when_held_to_the_end():
    per = {b: {'reward': (v, 0.0)} for b, v in zip((1, 2, 3, 4), (90, 95, 93, 95))}
    assert reached(per, (1, 2, 3, 4), 94) == 4
    assert reached(per, (1, 2, 3, 4), 93) == 2
    assert reached(per, (1, 2, 3, 4), 96) is None


def test_further_variants_are_paired_by_fold_and_seed_against_default_and_naive():
    budgets = [150, 261]

    def run(variant, seed, rewards):
        return {'variant': variant, 'fold': 0, 'seed': seed, 'ceiling': math.nan,
                'points': [{'budget': b, 'runs': b, 'reward_pct': r}
                           for b, r in zip(budgets, rewards)]}

    results = [run('default', 0, (94.0, 95.0)), run('default', 1, (90.0, 93.0)),
               run('naive', 0, (92.0, 94.0)), run('paper', 0, (93.0, 94.5)),
               run('paper', 1, (91.0, 93.5))]
    lines = other_pairs(results, budgets)
    # Seed 1 has no Naive run: against Naive only seed 0 pairs; an unpaired mean of
    # the two paper runs against Naive's one would read +0.00 at 150, not +1.00.
    assert lines == [
        'paired difference paper - default (same fold and seed, 2 pairs), mean ± 95 %: '
        '150: +0.00 ± 12.71, 261: +0.00 ± 6.35',
        'paired difference paper - naive (same fold and seed, 1 pairs), mean ± 95 %: '
        '150: +1.00 ± 0.00, 261: +0.50 ± 0.00']
    assert other_pairs([r for r in results if r['variant'] != 'paper'], budgets) == []


def test_target_3_is_judged_without_naive_against_each_runs_ceiling():
    budgets = [1044, 3000]

    def run(seed, at_3000, ceiling):
        return {'variant': 'default', 'fold': 0, 'seed': seed, 'ceiling': ceiling,
                'points': [{'budget': b, 'runs': min(b, 1500), 'reward_pct': r}
                           for b, r in zip(budgets, (90.0, at_3000))]}

    near = [run(0, 95.0, 95.2), run(1, 95.4, 95.3)]
    lines = targets(summarise(near, budgets), near, budgets)
    assert lines[0].startswith('targets 1 and 2 need')
    assert lines[-1].startswith('target 3 PASS') and 'gap +0.05' in lines[-1]
    far = [run(0, 95.0, 95.5), run(1, 95.0, 95.3)]
    assert targets(summarise(far, budgets), far, budgets)[-1].startswith('target 3 FAIL')
    # Without ceilings there is nothing to judge.
    bare = [dict(r, ceiling=math.nan) for r in far]
    assert not any(x.startswith('target 3') for x in targets(summarise(bare, budgets), bare,
                                                             budgets))


def test_one_rule_runs_a_single_needy_action_per_state(tmp_path):
    table = random_oracle_table(n_episodes=6, length=30, n_actions=3, dim=6, seed=6)
    cfg = _config(sample_rule='one', epsilon=0.9, delta=0.4)
    tau = pac_samples(3, 0.9, 0.4)
    sim = CountingSimulator(ReplaySimulator(table))
    with Store(os.path.join(tmp_path, 'o.sqlite')) as st:
        rep = Trainer(sim, st, cfg).run(120)
    sampled = [r for r in rep.history if r.phase == 'itrs' and not r.rejected]
    assert sampled
    ran = set()
    for r in rep.history:
        if r in sampled:
            assert len(r.simulated) == 1
            a = r.simulated[0]
            needy = [b for b in r.kept if r.counts[b] < tau]
            # The least sampled needy action, among those not run on the state before.
            fresh = [b for b in needy if (r.state_id, b) not in ran] or needy
            assert a in fresh and r.counts[a] == min(r.counts[b] for b in fresh)
            assert r.transition_action == a and not r.transition_counted
        ran.update((r.state_id, b) for b in r.simulated)
        ran.add((r.state_id, r.transition_action))
    # At most one run per state after the initial one (none for a pair run before).
    spent = np.diff([r.simulations for r in rep.history])
    assert set(spent.tolist()) <= {0, 1} and sim.runs == rep.history[-1].simulations


@pytest.mark.parametrize('rule', ['one', 'plausible_leaf'])
def test_a_paired_action_runs_with_its_partner_while_the_leaf_needs_it(tmp_path, rule):
    table = random_oracle_table(n_episodes=6, length=30, n_actions=3, dim=6, seed=6)
    cfg = _config(sample_rule=rule, epsilon=0.9, delta=0.4, plausible_width=1.0,
                  paired_actions='1/a2')
    with pytest.raises(ValueError, match="'a2' is neither an action name nor an index"):
        with Store(os.path.join(tmp_path, 'bad.sqlite')) as st:
            Trainer(ReplaySimulator(table), st, cfg)
    # One action under its name and its index is no pair: it would be run twice.
    same = dataclasses.replace(cfg, paired_actions=f'1/{table.action_names[1]}')
    with pytest.raises(ValueError, match='is not a pair'):
        with Store(os.path.join(tmp_path, 'same.sqlite')) as st:
            Trainer(ReplaySimulator(table), st, same)
    cfg = dataclasses.replace(cfg, paired_actions='2/1')
    tau = pac_samples(3, 0.9, 0.4)
    sim = CountingSimulator(ReplaySimulator(table))
    both = alone = 0
    ran = set()
    with Store(os.path.join(tmp_path, 'q.sqlite')) as st:
        for before, r in _steps(Trainer(sim, st, cfg), sim, 150):
            seen = {b for s, b in ran if s == r.state_id}
            ran.update((r.state_id, b) for b in r.simulated + [r.transition_action])
            if r.phase != 'itrs' or r.rejected:
                continue
            needy = [b for b in r.kept if r.counts[b] < tau]
            first = r.simulated[0] if len(r.simulated) == 1 else None
            if len(r.simulated) == 2:
                # the pair, both needy, the partner not run on the state before
                assert set(r.simulated) == {1, 2} and set(r.simulated) <= set(needy)
                assert sim.runs - before.runs == 2 - len(seen & {1, 2})
                both += 1
            elif first in (1, 2):
                # alone only when its partner is no longer needy or was run before
                partner = 3 - first
                assert partner not in needy or partner in seen
                alone += 1
            else:
                assert len(r.simulated) == 1 and first == 0
        stored = st.count_outcomes()
    assert both > 10 and alone > 0 and sim.runs == stored


def test_paired_actions_is_checked_when_the_config_is_made():
    for bad in ('sweep', 'sweep/sweep', 'a/b/c', 'a/b;b/c', '/b'):
        with pytest.raises(ValueError, match='paired_actions'):
            ITRSConfig(paired_actions=bad)
    assert ITRSConfig(paired_actions='sweep/sweep_long; 0/1').paired_actions


def test_leaf_statistics_stay_current_between_full_retrains(tmp_path):
    table = random_oracle_table(n_episodes=6, length=30, n_actions=2, dim=6, seed=7)
    cfg = _config(retrain_growth=0.5, epsilon=0.9, delta=0.4)
    with Store(os.path.join(tmp_path, 'g.sqlite')) as st:
        tr = Trainer(ReplaySimulator(table), st, cfg)
        full = []
        for _ in range(60):
            tr.run(1, train_at_end=False)
            full.append(tr._full_size)
            arrays = tr.dataset()
            # NUSE reads tau_i,t from the leaves: they hold every tuple of D.
            counts = sum(c for _l, c, _m, _a in tr.model.tree.leaves())
            assert np.array_equal(counts, np.sum(~np.isnan(arrays.R), axis=0))
        assert len(set(full)) < 20           # far fewer full retrains than iterations


def _steps(tr, sim, n):
    """Run ``n`` single iterations; yield what was known before each, and its record."""
    for _ in range(n):
        before = SimpleNamespace(
            arrays=tr.dataset(), state=None if sim.done else sim.state_id,
            x=np.asarray(sim.observe(), dtype=np.float32).astype(float), runs=sim.runs,
            model=tr.model)
        yield before, tr.run(1, train_at_end=False).history[-1]


def _plausible_at(cfg, arrays, x, candidates):
    """
    Return (sd, the plausible candidates at x) under the ridge model of D.

    The model of D as it was before the step, fitted independently here; None while
    an action has fewer than PLAUSIBLE_MIN_ROWS observed rows (no model is read).
    """
    from itrs_ros.core.imputation import RidgeRewards
    from itrs_ros.core.itrs.sampling import PLAUSIBLE_MIN_ROWS
    model = RidgeRewards(cfg.ridge_lam, cfg.ridge_coupling).fit(arrays.X, arrays.R)
    if model.n_observed.min() < PLAUSIBLE_MIN_ROWS:
        return None
    mu, sd = model.predict(x)[0], model.predict_sd(x)[0]
    floor = np.max(mu - cfg.plausible_width * sd)
    return sd, [b for b in candidates if mu[b] + cfg.plausible_width * sd[b] >= floor]


@pytest.mark.parametrize('rule', ['plausible', 'plausible_leaf'])
def test_plausible_rule_runs_the_least_known_plausible_action(tmp_path, rule):
    table = random_oracle_table(n_episodes=6, length=30, n_actions=3, dim=6, seed=6)
    cfg = _config(sample_rule=rule, epsilon=0.9, delta=0.4, plausible_width=1.0)
    tau = pac_samples(3, 0.9, 0.4)
    sim = CountingSimulator(ReplaySimulator(table))
    chosen_by_model = departs_from_one = reused = 0
    ran = set()
    with Store(os.path.join(tmp_path, 'p.sqlite')) as st:
        for before, r in _steps(Trainer(sim, st, cfg), sim, 150):
            seen = {b for s, b in ran if s == r.state_id}
            ran.update((r.state_id, b) for b in r.simulated + [r.transition_action])
            if r.phase == 'initial':
                continue
            assert sim.runs - before.runs <= 1        # one physics run per state at most
            if r.rejected or r.state_id != before.state:
                continue
            assert len(r.simulated) == 1
            a = r.simulated[0]
            needy = [b for b in r.kept if r.counts[b] < tau]
            fresh = [b for b in needy if b not in seen] or needy
            one = min(fresh, key=lambda b: (r.counts[b], b))
            judged = _plausible_at(cfg, before.arrays, before.x, needy)
            if judged is None:
                assert a == one
                continue
            sd, plausible = judged
            new = [b for b in plausible if b not in seen]
            if not plausible:
                assert a == one
            elif new:
                # the least known plausible action not yet run on the state, or under
                # 'plausible_leaf' the one its leaf has sampled least
                assert a in new
                if rule == 'plausible':
                    assert sd[a] == max(sd[b] for b in new)
                else:
                    assert r.counts[a] == min(r.counts[b] for b in new)
                chosen_by_model += 1
                departs_from_one += int(a != one)
            else:
                # its plausible actions were all run before: none is run again
                assert a in plausible and sim.runs == before.runs
                reused += 1
    assert chosen_by_model > 50 and departs_from_one > 10 and reused > 0


def test_plausible_transition_commits_the_leafs_least_sampled_plausible_action(tmp_path):
    table = random_oracle_table(n_episodes=6, length=30, n_actions=3, dim=6, seed=3)
    cfg = _config(transition='plausible', epsilon=0.9, delta=0.4, plausible_width=1.0,
                  stop_when_resolved=False)
    sim = CountingSimulator(ReplaySimulator(table))
    by_model = departs_from_tree = 0
    with Store(os.path.join(tmp_path, 't.sqlite')) as st:
        for before, r in _steps(Trainer(sim, st, cfg), sim, 150):
            if not r.rejected or r.leaf_id < 0 or r.state_id != before.state:
                continue
            tree_action = None if before.model is None else int(before.model.predict(before.x)[0])
            a = r.transition_action
            judged = _plausible_at(cfg, before.arrays, before.x, r.kept)
            if judged is None or not judged[1]:
                assert a == tree_action
                continue
            plausible = judged[1]
            # never an action the model rules out at x, nor one NUSE eliminated
            assert a in plausible
            assert r.counts[a] == min(r.counts[b] for b in plausible)
            by_model += 1
            departs_from_tree += int(a != tree_action)
    assert by_model > 20 and departs_from_tree > 5


def test_the_policy_a_run_ends_with_fills_d_with_the_policy_reward_model(tmp_path):
    from itrs_ros.core.itrs import policy_config, train_model
    from itrs_ros.core.itrs.trainer import decision_rewards, POLICY_SETTINGS
    table = random_oracle_table(n_episodes=6, length=15, n_actions=4, dim=65, seed=3)
    cfg = ITRSConfig(seed=0, budget=70, tree_time_limit=None)
    paper = ITRSConfig.paper()
    final_cfg = policy_config(cfg)
    assert policy_config(paper) is paper
    for loop, policy in POLICY_SETTINGS.items():
        # Each setting differs between the loop and the policy, and the paper has none.
        assert getattr(cfg, policy) != getattr(cfg, loop)
        assert getattr(paper, policy) == getattr(paper, loop)
        assert getattr(final_cfg, loop) == getattr(cfg, policy)
    with Store(os.path.join(tmp_path, 'run.sqlite')) as st:
        tr = Trainer(ReplaySimulator(table), st, cfg)
        tr.run(train_at_end=False)
        arrays = st.load_arrays(4)
        assert np.isnan(arrays.R).any()                    # one run per state: a fill
        final = tr.finish()
        assert tr.finish() is final                        # fitted once per D
        assert tr.make_policy().tree is final.tree
        want = train_model(arrays.X, arrays.R, policy_config(cfg))
        assert np.array_equal(final.predict(arrays.X), want.predict(arrays.X))
        assert final.tree.objective == pytest.approx(want.tree.objective)
        # The loop's own model (NUSE's leaves) keeps its reward model, without the prior.
        assert tr.model is not final
        loop = train_model(arrays.X, arrays.R, cfg)
        assert tr.model.tree.objective == pytest.approx(loop.tree.objective)
    # Taking the policy's settings one at a time, each changes the fill: none is a no-op.
    steps, fills = cfg, [decision_rewards(arrays.X, arrays.R, cfg)]
    for loop, policy in POLICY_SETTINGS.items():
        steps = dataclasses.replace(steps, **{loop: getattr(cfg, policy)})
        fills.append(decision_rewards(arrays.X, arrays.R, steps))
        assert not np.allclose(fills[-2], fills[-1]), loop
    assert np.array_equal(fills[-1], decision_rewards(arrays.X, arrays.R, final_cfg))
    # The policy decides on the predictions alone: observed rewards are replaced too.
    observed = ~np.isnan(arrays.R)
    assert not np.allclose(fills[-1][observed], arrays.R[observed])


@pytest.mark.parametrize('first', [False, True], ids=['rerun', 'new_states_first'])
def test_new_states_first_spends_no_run_on_a_state_seen_before(tmp_path, first):
    # Three trailers replayed three times over: states come round again.
    table = random_oracle_table(n_episodes=3, length=20, n_actions=3, dim=6, seed=4)
    cfg = _config(sample_rule='one', epsilon=0.9, delta=0.4, new_states_first=first,
                  max_iterations=3 * table.n_states)
    sim = CountingSimulator(ReplaySimulator(table))
    with Store(os.path.join(tmp_path, 'f.sqlite')) as st:
        tr = Trainer(sim, st, cfg)
        rep = tr.run(10_000, train_at_end=False)
        reward = {(r.outcome.state_id, r.outcome.action): r.outcome.reward
                  for r in st.outcomes()}
    run_on: dict = {}                          # state -> actions run on it so far
    skipped = reruns = 0
    for r in rep.history:
        before = run_on.setdefault(r.state_id, set())
        spent = {a for a in r.simulated if a not in before}
        if r.transition_counted:
            spent.add(r.transition_action)
        if before and first and skipped < r.simulations - len(spent):
            # Seen before, and skips are fewer than runs: no run, the best run committed.
            assert r.phase == 'seen' and not spent
            assert r.transition_action == max(
                before, key=lambda a: (reward[r.state_id, a], -a))
            skipped += 1
        else:
            assert r.phase != 'seen'
            reruns += bool(before and spent)
        before |= spent
    assert tr.counters.seen_skipped == skipped <= sim.runs
    # Either way the runs go on once every trailer has been seen.
    assert sim.runs > table.n_states and reruns > 0
    assert (skipped > 0) == first
