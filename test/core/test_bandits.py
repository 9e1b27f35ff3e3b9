"""Tests of the bandit routines: Algorithms 1-3 of the paper."""

import math

from itrs_ros.core.bandits import (leaf_resolved, nuse_select, pac_samples, paper_radius,
                                   select_actions, successive_elimination)
import numpy as np
import pytest


def test_pac_samples_matches_algorithm_1():
    # The paper's example: n = 7, eps = 0.1, delta = 0.05 -> 15778 simulations per leaf
    # (n * tau).
    tau = pac_samples(7, 0.1, 0.05)
    assert tau == pytest.approx(400.0 * math.log(280.0))
    assert 7 * math.ceil(tau) == 15778


@pytest.mark.parametrize('args, name', [
    ((0, 0.1, 0.05), 'n_actions'),
    ((2, 0.0, 0.05), 'epsilon'),
    ((2, 0.1, 1.0), 'delta'),
    ((2, 0.1, 0.0), 'delta'),
])
def test_pac_samples_rejects_bad_arguments(args, name):
    with pytest.raises(ValueError, match=name):
        pac_samples(*args)


def test_radius_is_hoeffding_union_bound():
    # n = 2, t = 1, delta = 0.05: log(4 * 1 * 2 / 0.05) = log(160).
    r = paper_radius(np.array([1000.0, 0.0]), 1, 2, 0.05)
    assert r[0] == pytest.approx(math.sqrt(2.0 / 1000.0 * math.log(160.0)))
    assert r[1] == math.inf


def test_eliminates_when_gap_exceeds_twice_the_largest_radius():
    # eps = sqrt(0.002 * log 160) = 0.10075, so 2 * eps = 0.2015.
    assert select_actions([1000, 1000], [0.9, 0.6], t=1, delta=0.05) == [0]
    assert select_actions([1000, 1000], [0.9, 0.7], t=1, delta=0.05) == [0, 1]


def test_uses_the_largest_radius_for_every_action():
    # Action 1 alone (4000 samples) would give 2 * eps = 0.1007 < 0.15, but the rule
    # compares to 2 * max_i eps_i = 0.2015 (action 0 has 1000 samples): nothing goes.
    assert select_actions([1000, 4000], [0.75, 0.6], t=1, delta=0.05) == [0, 1]
    assert select_actions([4000, 4000], [0.75, 0.6], t=1, delta=0.05) == [0]


def test_iteration_counter_widens_the_radius():
    # At t = 1000 the log term is log(4e6 * 2 / 0.05) = 18.89; eps = 0.194.
    assert select_actions([1000, 1000], [0.9, 0.6], t=1000, delta=0.05) == [0, 1]


def test_unsampled_action_blocks_elimination_and_may_have_nan_mean():
    sel = nuse_select([0, 5000, 5000], [math.nan, 0.9, 0.1], t=3, delta=0.05)
    assert sel.kept == [0, 1, 2]
    assert sel.max_radius == math.inf
    assert sel.max_mean == pytest.approx(0.9)


def test_single_action_is_always_kept():
    assert select_actions([0], [math.nan], t=1, delta=0.5) == [0]
    assert select_actions([3], [0.2], t=7, delta=0.5) == [0]


def test_ties_keep_every_best_action():
    kept = select_actions([5000, 5000, 5000], [0.5, 0.5, 0.1], t=2, delta=0.05)
    assert kept == [0, 1]


def test_gap_equal_to_threshold_is_kept():
    # Elimination needs a strictly larger gap; 0.75 - 0.25 == 2 * 0.25 exactly.
    def flat(counts, t, n, delta):
        return np.full(len(counts), 0.25)

    assert select_actions([1, 1], [0.75, 0.25], t=1, delta=0.5, bound=flat) == [0, 1]
    assert select_actions([1, 1], [0.75, 0.2], t=1, delta=0.5, bound=flat) == [0]


@pytest.mark.parametrize('kwargs, name', [
    ({'counts': [1, 1], 'means': [0.5, 0.5], 't': 1, 'delta': 0.0}, 'delta'),
    ({'counts': [1, 1], 'means': [0.5, 0.5], 't': 1, 'delta': 1.5}, 'delta'),
    ({'counts': [1, -1], 'means': [0.5, 0.5], 't': 1, 'delta': 0.1}, 'counts'),
    ({'counts': [1, 1, 1], 'means': [0.5, 0.5], 't': 1, 'delta': 0.1}, 'means'),
    ({'counts': [1, 1], 'means': [0.5, 1.2], 't': 1, 'delta': 0.1}, 'means'),
    ({'counts': [1, 1], 'means': [-0.1, 0.5], 't': 1, 'delta': 0.1}, 'means'),
    ({'counts': [1, 1], 'means': [math.nan, 0.5], 't': 1, 'delta': 0.1}, 'means'),
    ({'counts': [1, 1], 'means': [0.5, 0.5], 't': 0, 'delta': 0.1}, 't'),
    ({'counts': [], 'means': [], 't': 1, 'delta': 0.1}, 'counts'),
])
def test_select_actions_rejects_bad_arguments(kwargs, name):
    with pytest.raises(ValueError, match=rf'\b{name}\b'):
        select_actions(**kwargs)


def test_unknown_bound_is_rejected():
    with pytest.raises(ValueError, match='bound'):
        select_actions([1, 1], [0.5, 0.5], t=1, delta=0.1, bound='nope')


def test_mean_outside_range_is_ignored_where_unsampled():
    assert select_actions([0, 1], [5.0, 0.5], t=1, delta=0.1) == [0, 1]


def test_leaf_resolved_by_elimination_or_by_pac_count():
    tau = pac_samples(3, 0.35, 0.05)          # 156.3
    # Nothing eliminated, too few samples: unresolved.
    assert not leaf_resolved([10, 10, 10], [0.9, 0.5, 0.4], t=5, delta=0.05, epsilon=0.35)
    # Every action has tau samples: resolved even though nothing is eliminated.
    n = math.ceil(tau)
    assert leaf_resolved([n, n, n], [0.9, 0.85, 0.8], t=5, delta=0.05, epsilon=0.35)
    # One action short of tau: unresolved.
    assert not leaf_resolved([n, n, n - 1], [0.9, 0.85, 0.8], t=5, delta=0.05, epsilon=0.35)
    # The min is over chi_t: action 2 is eliminated, so its low count does not matter.
    # (eps = 0.07: tau = 3907; the eliminated action has 200 < tau samples.)
    counts = [5000, 5000, 200]
    assert select_actions(counts, [0.9, 0.85, 0.0], t=5, delta=0.05) == [0, 1]
    assert leaf_resolved(counts, [0.9, 0.85, 0.0], t=5, delta=0.05, epsilon=0.07)
    assert not leaf_resolved([5000, 5000, 200], [0.9, 0.85, 0.5], t=5, delta=0.05,
                             epsilon=0.07)
    # |chi_t| = 1 resolves regardless of counts.
    assert leaf_resolved([5000, 5000], [0.9, 0.1], t=5, delta=0.05, epsilon=0.01)


def _best_arm_losses(bound, delta, reps=300, steps=40, seed=12345):
    """
    Count runs of NUSE (Algorithm 3) where the best arm was ever eliminated.

    Every kept arm is sampled a random number of times per step (line 9: "sample any
    arm in chi_t, any number of times"), so counts are non-uniform as in ITRS.
    """
    rng = np.random.default_rng(seed)
    true_means = np.array([0.6, 0.55, 0.05])
    lost_best = eliminated_worst = 0
    for _ in range(reps):
        counts = np.ones(3)
        sums = (rng.random(3) < true_means).astype(float)
        best_lost = worst_gone = False
        for t in range(1, steps + 1):
            kept = select_actions(counts, sums / counts, t, delta, bound=bound)
            best_lost |= 0 not in kept
            worst_gone |= 2 not in kept
            k = np.array(kept)
            draws = rng.integers(0, 40, size=k.size)
            sums[k] += rng.binomial(draws, true_means[k])
            counts[k] += draws
        lost_best += best_lost
        eliminated_worst += worst_gone
    return lost_best, eliminated_worst


def test_nuse_keeps_best_arm_with_probability_at_least_one_minus_delta():
    delta, reps = 0.05, 300
    lost, worst_gone = _best_arm_losses('paper', delta, reps)
    assert lost <= delta * reps
    # The experiment has power: the clearly worse arm does get eliminated ...
    assert worst_gone >= 0.9 * reps
    # ... and a radius 8 times too small breaks the guarantee in the same experiment.
    lost_tight, _ = _best_arm_losses(lambda c, t, n, d: paper_radius(c, t, n, d) / 8.0,
                                     delta, reps)
    assert lost_tight > delta * reps


def test_successive_elimination_finds_best_arm():
    rng = np.random.default_rng(7)
    means = [0.9, 0.2, 0.1]
    res = successive_elimination(3, 0.05, lambda i: float(rng.random() < means[i]))
    assert res.best == 0 and res.surviving == [0]
    assert not res.stopped_early
    # Eliminated arms were sampled fewer times than the survivor (Algorithm 2).
    assert res.counts[1] < res.counts[0] and res.counts[2] < res.counts[0]


def test_successive_elimination_stops_early_at_pac_count():
    rng = np.random.default_rng(8)
    # Two equal arms never separate; the (eps, delta) version stops at tau.
    res = successive_elimination(2, 0.1, lambda i: float(rng.random() < 0.5), epsilon=0.5)
    assert res.stopped_early
    assert res.counts.tolist() == [math.ceil(pac_samples(2, 0.5, 0.1))] * 2
    assert res.best in (0, 1)


def test_successive_elimination_uses_initial_data_and_checks_it():
    res = successive_elimination(2, 0.1, lambda i: 1.0 if i == 0 else 0.0,
                                 initial=[[1.0] * 20, [0.0] * 20])
    assert res.best == 0 and res.surviving == [0] and res.rounds >= 1
    assert 20 < res.counts[1] < res.counts[0]
    with pytest.raises(ValueError, match='initial'):
        successive_elimination(2, 0.1, lambda i: 0.5, initial=[[1.0], [0.0, 0.0]])
    with pytest.raises(ValueError, match='sample'):
        successive_elimination(2, 0.1, lambda i: 2.0)
