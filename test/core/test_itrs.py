"""Tests of the ITRS loop (Algorithm 4) and its baselines over the Simulator contract."""

import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import textwrap
import time

from itrs_ros.core import simulator
from itrs_ros.core.bandits import pac_samples
from itrs_ros.core.itrs import (compare_methods, episode_seed, evaluate, ITRSConfig, Outcome,
                                simulations_to_reach, Simulator, train_model, Trainer)
from itrs_ros.core.store import Store
from itrs_ros.core.synthetic import SyntheticProblem
import numpy as np
import pytest


REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


@pytest.fixture
def fast_dir(tmp_path):
    """
    Yield a directory in RAM when there is one.

    The loop fsyncs every outcome, and these tests are about the algorithm, not the
    disk (test_store.py covers durability).
    """
    if os.path.isdir('/dev/shm') and os.access('/dev/shm', os.W_OK):
        d = tempfile.mkdtemp(dir='/dev/shm', prefix='itrs-test-')
        yield d
        shutil.rmtree(d, ignore_errors=True)
    else:
        yield str(tmp_path)


def _identity_config(**kw):
    base = {'epsilon': 0.45, 'delta': 0.45, 'binariser': 'identity', 'max_depth': 2, 'lam': 0.005,
            'stop_when_resolved': False, 'tree_time_limit': None}
    base.update(kw)
    return ITRSConfig.paper(**base)


def _rows(store):
    return [(r.outcome.state_id, r.outcome.action, r.kind, r.outcome.reward)
            for r in store.outcomes()]


def test_reexports_the_simulator_contract():
    assert Simulator is simulator.Simulator and Outcome is simulator.Outcome


def test_nuse_interval_holds_the_true_best_mean_over_a_whole_run(fast_dir):
    # Section VII.D: synthetic problem, delta = 0.05, epsilon = 0.35; the true best mean
    # 0.9 stays inside [max r_hat - max eps, max r_hat + max eps] at every iteration.
    sim = SyntheticProblem(seed=11, depth=2)
    cfg = _identity_config(epsilon=0.35, delta=0.05)
    with Store(os.path.join(fast_dir, 'nuse.sqlite')) as st:
        report = Trainer(sim, st, cfg).run(500)
    nuse = [r for r in report.history if r.phase == 'itrs']
    assert len(nuse) == 499
    finite = [r for r in nuse if math.isfinite(r.max_radius)]
    assert len(finite) > 400                      # every action sampled in the leaf
    for r in finite:
        assert r.max_mean - r.max_radius <= 0.9 <= r.max_mean + r.max_radius, r
    # The intervals are informative: they shrink well below the reward range.
    # (At the PAC count, 156, and t = 500: eps = sqrt(2/156 log(4 t^2 3 / 0.05)) = 0.48.)
    assert min(r.max_radius for r in finite) < 0.5
    # ... and the leaves resolved: states were rejected at the PAC count of 156.
    assert pac_samples(3, 0.35, 0.05) == pytest.approx(156.3, abs=0.1)
    assert report.counters.rejected_states > 0
    assert all(min(r.counts[i] for i in r.kept) >= 156 or len(r.kept) == 1
               for r in nuse if r.rejected)


def test_nuse_interval_covers_the_best_mean_in_every_stage(fast_dir):
    # docs/bounds.md section 8: the annealed stages use (epsilon_k, delta_k); their
    # interval must still hold the true best mean 0.9 of the synthetic problem.
    sim = SyntheticProblem(seed=11, depth=2)
    cfg = _identity_config(epsilon=0.6, delta=0.05, anneal=0.7, sample_rule='one',
                           retrain_growth=0.05)
    with Store(os.path.join(fast_dir, 'stages.sqlite')) as st:
        tr = Trainer(sim, st, cfg)
        report = tr.run(1500)
    assert tr.counters.stage >= 1
    finite = [r for r in report.history if r.phase == 'itrs' and math.isfinite(r.max_radius)]
    assert len(finite) > 1000
    for r in finite:
        assert r.max_mean - r.max_radius <= 0.9 <= r.max_mean + r.max_radius, r


@pytest.mark.parametrize('problem_seed', [2, 3])
def test_itrs_needs_fewer_simulations_than_naive_for_the_same_accuracy(fast_dir, problem_seed):
    # Section VII.B on the synthetic problem: unbalanced hidden parts (feature_p = 0.25)
    # so that common parts resolve while rare ones still need data.
    def make_sim():
        return SyntheticProblem(seed=problem_seed, depth=3, feature_p=0.25,
                                other_means=(0.3, 0.7))

    X_test, M_test = make_sim().sample_states(1000, stream_seed=987654321)
    runs = compare_methods(make_sim, _identity_config(max_depth=3), X_test, M_test,
                           iterations=800, every=40, directory=fast_dir,
                           methods=('itrs', 'naive'))
    itrs, naive = runs['itrs'], runs['naive']
    assert itrs.state_ids == naive.state_ids              # the same state stream
    target = naive.curve[-1][2].accuracy                  # what Naive ends with
    assert target > 0.95
    n_itrs = simulations_to_reach(itrs.curve, target, consecutive=3)
    n_naive = simulations_to_reach(naive.curve, target, consecutive=3)
    assert n_itrs is not None and n_naive is not None
    assert n_itrs < n_naive
    assert itrs.counters.simulations < naive.counters.simulations == 3 * 800
    assert itrs.counters.rejected_states > 0


def test_counters_match_the_store(fast_dir):
    for method in ('itrs', 'naive', 'random'):
        sim = SyntheticProblem(seed=4, depth=2)
        with Store(os.path.join(fast_dir, f'{method}.sqlite')) as st:
            tr = Trainer(sim, st, _identity_config(), method=method)
            rep = tr.run(250)
            c = rep.counters
            assert c.iterations == 250 and rep.stopped == 'iterations'
            assert c.selection_sims == st.count_outcomes('selection')
            assert c.transition_sims == st.count_outcomes('transition')
            assert rep.dataset_size == c.simulations
            # Every state visited: its actions were simulated as candidates or rejected.
            sims_per_state = [len(r.simulated) for r in rep.history]
            assert c.rejected_actions == 3 * 250 - sum(sims_per_state)
            assert c.rejected_states == sum(1 for r in rep.history if r.rejected)
            if method == 'naive':
                assert sims_per_state == [3] * 250 and c.transition_sims == 0
            if method == 'random':
                assert sims_per_state == [3] + [2] * 249     # skips 1 of 3 after the first
            if method == 'itrs':
                # A rejected state costs exactly its (counted) transition.
                rejected = [r for r in rep.history if r.rejected]
                assert rejected and all(r.transition_counted for r in rejected)
                assert c.transition_sims == len(rejected)


def test_random_rejector_is_seeded_and_keeps_at_least_one(fast_dir):
    kept = []
    for run in range(2):
        sim = SyntheticProblem(seed=1, n_actions=2, depth=1)
        with Store(os.path.join(fast_dir, f'r{run}.sqlite')) as st:
            rep = Trainer(sim, st, _identity_config(seed=5), method='random').run(60)
        kept.append([tuple(r.kept) for r in rep.history])
    assert kept[0] == kept[1]
    assert all(len(k) == 1 for k in kept[0][1:])         # half of 2 actions
    assert {k[0] for k in kept[0][1:]} == {0, 1}          # both get picked over time


def test_budget_stops_the_run_exactly(fast_dir):
    sim = SyntheticProblem(seed=2, depth=2)
    with Store(os.path.join(fast_dir, 'b.sqlite')) as st:
        rep = Trainer(sim, st, _identity_config(budget=50), method='naive').run()
        assert rep.stopped == 'budget' and rep.simulations == 50
        assert st.count_outcomes() == 50
    # A larger budget on the same store continues: 16 full states + 2 of the 17th, then
    # the 17th state is finished without re-running its 2 stored actions.
    sim = SyntheticProblem(seed=2, depth=2)
    with Store(os.path.join(fast_dir, 'b.sqlite')) as st:
        rep = Trainer(sim, st, _identity_config(budget=60), method='naive').run()
        assert rep.simulations == 60 == st.count_outcomes()
        pairs = [(r.outcome.state_id, r.outcome.action) for r in st.outcomes()]
        assert len(set(pairs)) == len(pairs)


def test_finish_publishes_a_tree_searched_on_the_whole_dataset(fast_dir):
    # Between full retrains the loop refits the leaves of an older tree; the model a
    # run ends with is searched again on all of D, as a fresh fit on D would be.
    cfg = _identity_config(budget=120, retrain_growth=10.0)
    with Store(os.path.join(fast_dir, 'f.sqlite')) as st:
        tr = Trainer(SyntheticProblem(seed=4, depth=2), st, cfg)
        assert tr.run().stopped == 'budget'
        assert not tr.model.tree.optimal                                # a refit
        model = tr.finish()
        arrays = tr.dataset()
        fresh = train_model(arrays.X, arrays.R, cfg)
        assert model.tree.optimal and model.n_train == arrays.X.shape[0]
        assert model.tree == fresh.tree
        assert tr.finish() is model                   # nothing left to refit: no retrain


def test_stops_when_every_leaf_is_resolved(fast_dir):
    sim = SyntheticProblem(seed=6, depth=1)
    cfg = _identity_config(max_depth=1, stop_when_resolved=True, epsilon=0.9, delta=0.5)
    with Store(os.path.join(fast_dir, 's.sqlite')) as st:
        rep = Trainer(sim, st, cfg).run(400)
    assert rep.stopped == 'resolved' and rep.remaining_leaves == 0 and rep.n_leaves >= 1
    assert rep.counters.iterations < 400


# The default refits leaves between full retrains (retrain_growth): a resumed run must
# refit the same searched tree, not search a new one (it differed at 30, 47 and 61).
@pytest.mark.parametrize('cfg', [_identity_config(),
                                 ITRSConfig(binariser='identity', max_depth=2,
                                            tree_time_limit=None)],
                         ids=['paper', 'default'])
def test_resumed_run_equals_an_uninterrupted_one(fast_dir, cfg):
    with Store(os.path.join(fast_dir, 'ref.sqlite')) as st:
        Trainer(SyntheticProblem(seed=9, depth=2), st, cfg).run(100)
        ref = _rows(st)
    for cut in (30, 47, 61):
        path = os.path.join(fast_dir, f'split{cut}.sqlite')
        with Store(path) as st:
            Trainer(SyntheticProblem(seed=9, depth=2), st, cfg).run(cut)
        with Store(path) as st:
            tr = Trainer(SyntheticProblem(seed=9, depth=2), st, cfg)   # a fresh simulator
            assert tr.counters.iterations == cut
            tr.run(100 - cut)
            assert _rows(st) == ref, cut


def test_a_resumed_run_rebuilds_its_state_from_the_stored_spec(fast_dir):
    """A backend with specs and no restore() (the replay) resumes in a fresh process."""
    from sim_bridge.random_table import random_oracle_table
    from sim_bridge.replay import ReplaySimulator

    table = random_oracle_table(n_episodes=4, length=15, n_actions=3, dim=6, seed=4)
    cfg = _identity_config(binariser='thermometer', epsilon=0.9, delta=0.4)
    with Store(os.path.join(fast_dir, 'ref.sqlite')) as st:
        Trainer(ReplaySimulator(table), st, cfg).run(45)
        ref = _rows(st)
    path = os.path.join(fast_dir, 'cut.sqlite')
    with Store(path) as st:
        Trainer(ReplaySimulator(table), st, cfg).run(20)
        stored = st.get_meta('itrs.state_id')
    fresh = ReplaySimulator(table)                   # at the start of its first trailer
    assert fresh.state_id != stored
    with Store(path) as st:
        tr = Trainer(fresh, st, cfg)
        assert fresh.state_id == stored and tr.counters.iterations == 20
        tr.run(25)
        assert _rows(st) == ref
        # a spec of another state than the stored id is refused, not trained on
        st.set_meta('itrs.state_spec', fresh.state_spec(int(table.state_ids[0])))
        with pytest.raises(RuntimeError, match='rebuilt state'):
            Trainer(ReplaySimulator(table), st, cfg)


def test_resume_refuses_a_different_config_or_method(fast_dir):
    path = os.path.join(fast_dir, 'c.sqlite')
    with Store(path) as st:
        Trainer(SyntheticProblem(seed=1), st, _identity_config()).run(3)
    with Store(path) as st:
        with pytest.raises(ValueError, match='config'):
            Trainer(SyntheticProblem(seed=1), st, _identity_config(lam=0.5))
        with pytest.raises(ValueError, match='method'):
            Trainer(SyntheticProblem(seed=1), st, _identity_config(), method='naive')
        # A larger budget is allowed.
        Trainer(SyntheticProblem(seed=1), st, _identity_config(budget=1000))


_CHILD = textwrap.dedent("""
    import sys, time
    from itrs_ros.core.itrs import ITRSConfig, Trainer
    from itrs_ros.core.store import Store
    from itrs_ros.core.synthetic import SyntheticProblem

    class Slow(SyntheticProblem):
        def simulate(self, state_id, action, commit=False):
            time.sleep(0.004)           # a kill lands inside runs as well as between them
            return super().simulate(state_id, action, commit)

    cfg = ITRSConfig.paper(epsilon=0.45, delta=0.45, binariser='identity', max_depth=2,
                           lam=0.005, stop_when_resolved=False, tree_time_limit=None)
    tr = Trainer(Slow(seed=9, depth=2), Store(sys.argv[1]), cfg)
    tr.run(10_000, callback=lambda t, r: print(t.counters.iterations, flush=True))
""")


def test_resume_after_sigkill_loses_nothing_and_reruns_nothing(fast_dir):
    cfg = _identity_config()
    with Store(os.path.join(fast_dir, 'ref.sqlite')) as st:
        Trainer(SyntheticProblem(seed=9, depth=2), st, cfg).run(120)
        ref = _rows(st)
    path = os.path.join(fast_dir, 'killed.sqlite')
    for stop_after in (25, 60):
        child = subprocess.Popen([sys.executable, '-c', _CHILD, path], cwd=REPO,
                                 stdout=subprocess.PIPE, text=True)
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline:
            line = child.stdout.readline()
            if not line or int(line) >= stop_after:
                break
        time.sleep(0.013)                 # land somewhere inside the next iteration
        os.kill(child.pid, signal.SIGKILL)
        child.wait(timeout=30)
    with Store(path) as st:
        tr = Trainer(SyntheticProblem(seed=9, depth=2), st, cfg)
        assert 60 <= tr.counters.iterations < 120
        tr.run(120 - tr.counters.iterations)
        rows = _rows(st)
        assert tr.counters.selection_sims == st.count_outcomes('selection')
        assert tr.counters.transition_sims == st.count_outcomes('transition')
    assert rows == ref


def test_transition_rules(fast_dir):
    results = {}
    for rule in ('best_observed', 'policy', 'random', 'stream'):
        sim = SyntheticProblem(seed=3, depth=2)
        with Store(os.path.join(fast_dir, f'{rule}.sqlite')) as st:
            tr = Trainer(sim, st, _identity_config(transition=rule), method='random')
            rep = tr.run(40)
        results[rule] = rep
        for r in rep.history:
            if rule in ('best_observed', 'stream'):
                assert r.transition_action in r.simulated
            assert r.transition_counted == (rule != 'stream'
                                            and r.transition_action not in r.simulated)
    assert results['stream'].counters.transition_sims == 0
    assert results['random'].counters.transition_sims > 0
    assert results['policy'].counters.transition_sims > 0
    # The state stream does not depend on the rule.
    streams = {k: [r.state_id for r in v.history] for k, v in results.items()}
    assert len({tuple(s) for s in streams.values()}) == 1


def test_evaluate_counts_ties_as_correct_and_reports_oracle_percentage():
    R = np.array([[0.9, 0.5], [0.4, 0.4], [0.2, 0.8]])
    ev = evaluate(lambda X: np.array([0, 1, 0]), np.zeros((3, 2)), R)
    assert ev.accuracy == pytest.approx(2 / 3)
    assert ev.reward_pct == pytest.approx(100 * (0.9 + 0.4 + 0.2) / (0.9 + 0.4 + 0.8))
    with pytest.raises(ValueError, match='R_full'):
        evaluate(lambda X: np.zeros(3, dtype=int), np.zeros((3, 2)), np.full((3, 2), np.nan))


class _DepthMapWorld:
    """A small continuous-feature backend: 8x8 'depth map' + EHCPBU, 2 actions."""

    action_names = ('pick', 'sweep')

    def __init__(self):
        self._k, self._stream = 0, 0

    @property
    def state_id(self):
        return self._stream * 100_000 + self._k

    @property
    def done(self):
        return self._k >= 50

    def reset(self, seed):
        self._stream, self._k = seed % 1000, 0
        return self.state_id

    def _x(self):
        rng = np.random.default_rng([self._stream, self._k])
        return np.r_[rng.random(64), rng.gamma(2.0, 2.0)]

    def observe(self):
        return self._x()

    def simulate(self, state_id, action, commit=False):
        if state_id != self.state_id:
            raise ValueError(f'state_id {state_id} is not current')
        x = self._x()
        reward = float(np.clip(x[64] / 8.0, 0, 1)) if action == 0 else float(x[56:64].mean())
        if commit:
            self._k += 1
        return Outcome(state_id=state_id, action=action, reward=reward,
                       next_state_id=self.state_id, committed=commit,
                       trailer_empty=commit and self.done)


@pytest.mark.parametrize('binariser', ['encoder', 'thermometer'])
def test_loop_runs_on_continuous_features_across_episodes(fast_dir, binariser):
    sim = _DepthMapWorld()
    assert isinstance(sim, Simulator)
    cfg = ITRSConfig(binariser=binariser, m=6, encoder_epochs=15, thermometer_levels=1,
                     max_depth=2, initial_states=4, stop_when_resolved=False,
                     retrain_every=10, tree_time_limit=30.0)
    with Store(os.path.join(fast_dir, 'c.sqlite')) as st:
        tr = Trainer(sim, st, cfg)
        rep = tr.run(70)
        assert rep.counters.episode == 1                  # one trailer emptied after 50
        assert [r.phase for r in rep.history[:5]] == ['initial'] * 4 + ['itrs']
        assert rep.n_leaves >= 1 and tr.model.tree.n_features == tr.model.binariser.m
        eps = set(st.load_arrays().state_ids // 100_000)
        assert eps == {episode_seed(0, 0) % 1000, episode_seed(0, 1) % 1000}
        decision = tr.make_policy().decide(sim.observe())
        assert decision.action in (0, 1)
