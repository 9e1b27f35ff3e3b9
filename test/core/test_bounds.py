"""Tests of the KL (Chernoff) confidence radius, RADIUS_RULES['kl'] (docs/bounds.md)."""

import math

from itrs_ros.core.bandits import (kl_confidence_bounds, kl_radius, leaf_resolved, nuse_select,
                                   paper_radius, RADIUS_RULES, select_actions)
import numpy as np
import pytest


def _log_term(t, n, delta):
    return math.log(4.0 * t * t * n / delta)


def test_kl_rule_is_registered_and_paper_stays_default():
    assert RADIUS_RULES['kl'] is kl_radius
    assert RADIUS_RULES['paper'] is paper_radius
    # The default of select_actions is still the paper's radius.
    sel = nuse_select([30, 30], [0.95, 0.6], t=2, delta=0.2)
    assert sel.radii == pytest.approx(paper_radius(np.array([30.0, 30.0]), 2, 2, 0.2))


@pytest.mark.parametrize('t, n, delta', [(1, 2, 0.45), (7, 3, 0.05), (500, 2, 0.45)])
def test_never_wider_than_half_the_paper_radius(t, n, delta):
    # Pinsker: kl(p, q) >= 2 (p - q)^2, so the KL radius is at most
    # sqrt(c / (2 tau)) = paper_radius / 2, at every count and every mean.
    counts = np.repeat(np.arange(1, 400, 7, dtype=float), 21)
    means = np.tile(np.linspace(0.0, 1.0, 21), counts.size // 21)
    kl = kl_radius(counts, t, n, delta, means=means)
    paper = paper_radius(counts, t, n, delta)
    assert np.all(kl <= paper / 2.0 + 1e-12)
    assert np.all(kl > 0.0)
    # Much tighter where the variance p(1 - p) is small: at r_hat in {0, 1} with 100+
    # samples it is below 0.6 of that bound (0.34 at t = 5, n = 2, delta = 0.45).
    edge = ((means == 0.0) | (means == 1.0)) & (counts >= 100)
    assert np.all(kl[edge] < 0.6 * paper[edge] / 2.0)


def test_bounds_solve_the_kl_equation():
    counts = np.array([3.0, 40.0, 40.0, 1000.0])
    means = np.array([0.5, 0.1, 0.75, 0.33])
    t, n, delta = 4, 2, 0.45
    level = _log_term(t, n, delta) / counts
    lower, upper = kl_confidence_bounds(counts, means, t, n, delta)

    def kl(p, q):
        return p * math.log(p / q) + (1 - p) * math.log((1 - p) / (1 - q))

    for i in range(counts.size):
        assert lower[i] < means[i] < upper[i]
        for q, root in ((upper[i], True), (lower[i], True)):
            if 0.0 < q < 1.0 and root:
                assert kl(means[i], q) == pytest.approx(level[i], rel=1e-6)


def test_unsampled_action_gets_infinite_radius():
    r = kl_radius(np.array([0.0, 10.0]), 1, 2, 0.1, means=np.array([math.nan, 0.5]))
    assert r[0] == math.inf and math.isfinite(r[1])
    lower, upper = kl_confidence_bounds(np.array([0.0]), np.array([math.nan]), 1, 1, 0.1)
    assert (lower[0], upper[0]) == (0.0, 1.0)


def test_extreme_means_have_closed_forms():
    # r_hat = 0: kl(0, q) = -log(1 - q), so U = 1 - exp(-c/tau) and L = 0.
    # r_hat = 1: kl(1, q) = -log q, so L = exp(-c/tau) and U = 1.
    t, n, delta = 3, 2, 0.45
    counts = np.array([5.0, 5.0, 1.0])
    means = np.array([0.0, 1.0, 1.0])
    c = _log_term(t, n, delta)
    lower, upper = kl_confidence_bounds(counts, means, t, n, delta)
    assert lower[0] == 0.0 and upper[0] == pytest.approx(1.0 - math.exp(-c / 5.0), rel=1e-9)
    assert upper[1] == 1.0 and lower[1] == pytest.approx(math.exp(-c / 5.0), rel=1e-9)
    radii = kl_radius(counts, t, n, delta, means=means)
    assert radii[0] == pytest.approx(1.0 - math.exp(-c / 5.0), rel=1e-9)
    assert radii[2] == pytest.approx(1.0 - math.exp(-c), rel=1e-9)
    assert np.all(upper <= 1.0) and np.all(lower >= 0.0)


def test_without_means_falls_back_to_the_bound_valid_for_every_mean():
    counts = np.array([10.0, 0.0])
    r = kl_radius(counts, 2, 2, 0.3)
    assert r[0] == pytest.approx(math.sqrt(_log_term(2, 2, 0.3) / 20.0))
    assert r[1] == math.inf
    for p in np.linspace(0.0, 1.0, 41):
        assert kl_radius(counts[:1], 2, 2, 0.3, means=np.array([p]))[0] <= r[0] + 1e-12


@pytest.mark.parametrize('mu, tau, noise', [(0.5, 20, 'bernoulli'), (0.9, 20, 'bernoulli'),
                                            (0.03, 50, 'bernoulli'), (0.7, 8, 'beta')])
def test_covers_the_true_mean_with_the_promised_probability(mu, tau, noise):
    # The event xi_i,t = {|r_hat - r| <= eps} must fail with probability at most
    # delta / (2 t^2 n) (appendix); with t = n = 1 and delta = 0.9 that is 0.45, large
    # enough to measure. Seeded Monte Carlo, 3 standard errors of slack.
    t, n, delta, trials = 1, 1, 0.9, 20000
    rng = np.random.default_rng(1234)
    if noise == 'bernoulli':
        samples = rng.random((trials, tau)) < mu
    else:
        samples = rng.beta(mu * 4.0, (1.0 - mu) * 4.0, size=(trials, tau))
    r_hat = samples.mean(axis=1)
    counts = np.full(trials, float(tau))
    radii = kl_radius(counts, t, n, delta, means=r_hat)
    miss = float(np.mean(np.abs(r_hat - mu) > radii))
    promised = delta / (2.0 * t * t * n)
    assert miss <= promised + 3.0 * math.sqrt(promised * (1 - promised) / trials)
    # Each side alone: P(mu outside the one-sided bound) <= exp(-c) = promised / 2.
    lower, upper = kl_confidence_bounds(counts, r_hat, t, n, delta)
    for side in (np.mean(mu > upper), np.mean(mu < lower)):
        assert side <= promised / 2 + 3.0 * math.sqrt(promised / 2 / trials)


def test_kl_rule_eliminates_with_fewer_samples_than_the_paper():
    # 40 samples each, means 0.95 vs 0.3, t = 5, delta = 0.45: the paper's 2 max eps is
    # 2 * sqrt(2/40 * log(4*25*2/0.45)) = 1.10 (nothing goes); the KL rule's is < 0.55.
    counts, means = [40, 40], [0.95, 0.3]
    assert select_actions(counts, means, t=5, delta=0.45) == [0, 1]
    assert select_actions(counts, means, t=5, delta=0.45, bound='kl') == [0]
    assert leaf_resolved(counts, means, 5, 0.45, 0.45, bound='kl')


def test_kl_rule_keeps_the_best_action_in_a_nuse_run():
    # Algorithm 3 with the KL radius: over seeded bandit runs the best arm is eliminated
    # in no more than a delta fraction of them (P(xi) >= 1 - delta).
    rng = np.random.default_rng(7)
    mus = np.array([0.8, 0.65, 0.3])
    delta, runs, lost = 0.2, 60, 0
    for _ in range(runs):
        sums, counts, chi = np.zeros(3), np.zeros(3), [0, 1, 2]
        for t in range(1, 200):
            for i in chi:
                sums[i] += rng.random() < mus[i]
                counts[i] += 1
            means = np.where(counts > 0, sums / np.maximum(counts, 1), np.nan)
            kept = select_actions(counts, means, t=t, delta=delta, bound='kl')
            chi = [i for i in chi if i in kept]
            if len(chi) == 1:
                break
        lost += 0 not in chi
    assert lost / runs <= delta
