"""Tests of the synthetic problem (section VII.D) as a Simulator backend."""

from itrs_ros.core.simulator import Simulator
from itrs_ros.core.synthetic import SyntheticProblem
import numpy as np
import pytest


def test_is_a_simulator_with_50_binary_features_and_3_actions():
    sim = SyntheticProblem(seed=3)
    assert isinstance(sim, Simulator)
    assert len(sim.action_names) == 3
    sim.reset(11)
    x = sim.observe()
    assert x.shape == (50,) and set(np.unique(x)) <= {0.0, 1.0}


def test_best_action_of_every_part_has_mean_0_9_and_others_lower():
    sim = SyntheticProblem(seed=5, depth=3)
    means = sim.part_means
    assert means.shape == (8, 3)
    np.testing.assert_allclose(means.max(axis=1), 0.9)
    assert np.all(np.sort(means, axis=1)[:, -2] < 0.9)      # a unique best per part
    assert len(set(sim.part_best.tolist())) == 3             # every action is best somewhere
    X, M = sim.sample_states(400, stream_seed=77)
    np.testing.assert_allclose(M.max(axis=1), 0.9)


def test_commit_false_stays_and_commit_true_moves_on():
    sim = SyntheticProblem(seed=1)
    s0 = sim.reset(4)
    x0 = sim.observe()
    o = sim.simulate(s0, 2)
    assert sim.state_id == s0 and not o.committed and o.next_state_id == s0
    assert sim.simulate(s0, 2).reward == o.reward            # the same trial replayed
    o = sim.simulate(s0, 0, commit=True)
    assert o.committed and o.next_state_id == sim.state_id != s0
    assert not np.array_equal(sim.observe(), x0) or sim.state_id != s0
    with pytest.raises(ValueError, match='state_id'):
        sim.simulate(s0, 0)
    with pytest.raises(ValueError, match='action'):
        sim.simulate(sim.state_id, 3)


def test_state_stream_does_not_depend_on_actions():
    a, b = SyntheticProblem(seed=2), SyntheticProblem(seed=2)
    a.reset(9), b.reset(9)
    for k in range(20):
        assert a.state_id == b.state_id
        np.testing.assert_array_equal(a.observe(), b.observe())
        a.simulate(a.state_id, k % 3, commit=True)
        b.simulate(b.state_id, (k + 1) % 3, commit=True)


def test_rewards_are_random_with_the_part_means():
    for noise in ('bernoulli', 'beta'):
        sim = SyntheticProblem(seed=8, depth=2, noise=noise)
        sim.reset(1)
        rewards, means = [], []
        for _ in range(3000):
            s = sim.state_id
            mu = sim.true_means(sim.observe())
            rewards.append([sim.simulate(s, a).reward for a in range(3)])
            means.append(mu)
            sim.simulate(s, 0, commit=True)
        r, m = np.array(rewards), np.array(means)
        assert np.all((r >= 0) & (r <= 1))
        # Mean of (reward - true mean) is 0 within 4 standard errors.
        err = (r - m).mean(axis=0)
        assert np.all(np.abs(err) < 4 * 0.5 / np.sqrt(len(r)))


def test_restore_returns_to_a_state_and_episodes_end():
    sim = SyntheticProblem(seed=4, episode_length=3)
    s0 = sim.reset(2)
    for _ in range(3):
        o = sim.simulate(sim.state_id, 1, commit=True)
    assert sim.done and o.trailer_empty
    with pytest.raises(ValueError, match='terminal'):
        sim.simulate(sim.state_id, 0)
    x0 = SyntheticProblem(seed=4).features_of(s0)
    sim.restore(s0)
    assert sim.state_id == s0 and not sim.done
    np.testing.assert_array_equal(sim.observe(), x0)


def test_same_seed_same_problem_different_seed_different_problem():
    a, b, c = SyntheticProblem(seed=1), SyntheticProblem(seed=1), SyntheticProblem(seed=2)
    np.testing.assert_array_equal(a.part_means, b.part_means)
    assert a.partition == b.partition
    assert not np.array_equal(a.part_means, c.part_means)


@pytest.mark.parametrize('kwargs, name', [
    ({'n_actions': 1}, 'n_actions'), ({'best_mean': 1.5}, 'best_mean'),
    ({'other_means': (0.5, 0.95)}, 'other_means'), ({'noise': 'gauss'}, 'noise'),
    ({'feature_p': 1.0}, 'feature_p'),
])
def test_rejects_bad_arguments(kwargs, name):
    with pytest.raises(ValueError, match=name):
        SyntheticProblem(**kwargs)
