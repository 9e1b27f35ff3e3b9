"""Tests for itrs_ros.core.imputation and the trees that decide on filled-in rewards."""

from __future__ import annotations

import dataclasses

from itrs_ros.core.imputation import decision_rewards, ridge_fill
from itrs_ros.core.itrs import ITRSConfig, train_model
from itrs_ros.core.tree import fit
import numpy as np
import pytest


def _sparse(rng: np.random.Generator, n_rows: int, d: int, n: int, keep: float):
    """Rewards linear in x per action, with a share ``keep`` of the entries observed."""
    X = rng.uniform(0.0, 1.0, (n_rows, d))
    W = rng.uniform(-0.2, 0.2, (d, n))
    full = np.clip(0.5 + (X - 0.5) @ W, 0.0, 1.0)
    R = np.where(rng.uniform(size=full.shape) < keep, full, np.nan)
    one = rng.integers(0, n, n_rows)              # every row has a reward observed
    R[np.arange(n_rows), one] = full[np.arange(n_rows), one]
    return X, R, full


def _reference_ridge(Z: np.ndarray, y: np.ndarray, lam: float, Zq: np.ndarray) -> np.ndarray:
    """Ridge as an augmented least-squares problem, solved by lstsq (no normal equations)."""
    d = Z.shape[1]
    aug = np.r_[np.c_[Z, np.ones(Z.shape[0])], np.c_[np.sqrt(lam) * np.eye(d), np.zeros((d, 1))]]
    w = np.linalg.lstsq(aug, np.r_[y, np.zeros(d)], rcond=None)[0]
    return np.c_[Zq, np.ones(Zq.shape[0])] @ w


def test_ridge_fill_keeps_observed_and_matches_a_reference_solver() -> None:
    rng = np.random.default_rng(3)
    X, R, _ = _sparse(rng, 200, 6, 3, 0.4)
    lam = 5.0
    out = ridge_fill(X, R, lam)
    obs = ~np.isnan(R)
    assert np.array_equal(out[obs], R[obs])
    assert not np.isnan(out).any() and out.min() >= 0.0 and out.max() <= 1.0
    # Each action is fitted on the rows where it was observed, on columns
    # standardised over every row of X.
    Z = (X - X.mean(axis=0)) / X.std(axis=0)
    for a in range(R.shape[1]):
        o = obs[:, a]
        ref = np.clip(_reference_ridge(Z[o], R[o, a], lam, Z[~o]), 0.0, 1.0)
        assert np.allclose(out[~o, a], ref, atol=1e-9)


def test_observed_weight_blends_observed_rewards_with_the_reference_prediction() -> None:
    rng = np.random.default_rng(6)
    X, R, _ = _sparse(rng, 150, 5, 3, 0.5)
    lam = 3.0
    obs = ~np.isnan(R)
    Z = (X - X.mean(axis=0)) / X.std(axis=0)
    ref = np.column_stack([np.clip(_reference_ridge(Z[obs[:, a]], R[obs[:, a], a], lam, Z),
                                   0.0, 1.0) for a in range(R.shape[1])])
    for w in (0.0, 0.3, 1.0):
        out = ridge_fill(X, R, lam, observed_weight=w)
        assert np.allclose(out[~obs], ref[~obs], atol=1e-9)
        assert np.allclose(out[obs], w * R[obs] + (1.0 - w) * ref[obs], atol=1e-9)
    # Complete rewards are smoothed too unless w = 1.
    full = ridge_fill(X, R, lam)
    assert np.array_equal(ridge_fill(X, full, lam, observed_weight=1.0), full)
    assert not np.allclose(ridge_fill(X, full, lam, observed_weight=0.0), full)
    for bad in (-0.1, 1.5, float('nan')):
        with pytest.raises(ValueError, match='observed_weight'):
            ridge_fill(X, R, lam, observed_weight=bad)


def test_ridge_fill_recovers_linear_rewards() -> None:
    rng = np.random.default_rng(4)
    X, R, full = _sparse(rng, 400, 5, 4, 0.3)
    out = ridge_fill(X, R, 1e-3)
    miss = np.isnan(R)
    assert np.abs(out[miss] - full[miss]).max() < 0.02
    # A heavy penalty shrinks every prediction to the action's observed mean.
    flat = ridge_fill(X, R, 1e6)
    for a in range(R.shape[1]):
        assert np.allclose(flat[miss[:, a], a], np.nanmean(R[:, a]), atol=1e-3)


def test_ridge_fill_edge_cases() -> None:
    X = np.array([[0.0], [1.0], [2.0]])
    R = np.array([[0.2, np.nan], [0.4, np.nan], [np.nan, np.nan]])
    out = ridge_fill(X, R, 1.0)
    assert np.allclose(out[:, 1], 0.3)           # never observed: the mean of all rewards
    full = np.array([[0.2, 0.1], [0.4, 0.3], [0.6, 0.5]])
    assert np.array_equal(ridge_fill(X, full, 1.0), full)
    with pytest.raises(ValueError, match='lam'):
        ridge_fill(X, R, 0.0)
    with pytest.raises(ValueError, match='share N'):
        ridge_fill(X[:2], R, 1.0)
    with pytest.raises(ValueError, match='impute'):
        decision_rewards(X, R, 'mean', 1.0)
    assert decision_rewards(X, R, 'none', 1.0) is not None
    assert np.array_equal(np.isnan(decision_rewards(X, R, 'none', 1.0)), np.isnan(R))


def test_refit_leaves_decides_on_decide_and_counts_observed() -> None:
    rng = np.random.default_rng(5)
    Xb = rng.integers(0, 2, (150, 4)).astype(np.uint8)
    R = np.where(rng.uniform(size=(150, 3)) < 0.4, rng.uniform(size=(150, 3)), np.nan)
    R[:, 0] = np.where(np.isnan(R).all(axis=1), 0.5, R[:, 0])
    decide = np.where(np.isnan(R), rng.uniform(size=R.shape), R)
    t = fit(Xb, decide, 0.0, 2)
    t2 = t.refit_leaves(Xb, R, decide=decide)
    leaf_of = t2.apply(Xb)
    for lid, counts, means, action in t2.leaves():
        rows = leaf_of == lid
        assert np.array_equal(counts, (~np.isnan(R[rows])).sum(axis=0))
        assert np.allclose(means, np.nanmean(np.where(rows[:, None], R, np.nan), axis=0),
                           equal_nan=True)
        assert action == int(np.argmax(decide[rows].mean(axis=0)))
    assert t2.objective == pytest.approx(t.objective, abs=1e-12)
    with pytest.raises(ValueError, match='decide'):
        t.refit_leaves(Xb, R, decide=decide[:, :2])


@pytest.mark.parametrize('binariser', ['thermometer', 'encoder', 'reward_bits'])
def test_train_model_with_ridge_keeps_observed_leaf_statistics(binariser: str) -> None:
    """NUSE reads the leaves' counts and means: they must be the observed ones."""
    rng = np.random.default_rng(6)
    X, R, _ = _sparse(rng, 160, 5, 3, 0.3)
    cfg = ITRSConfig(binariser=binariser, encoder_epochs=20, seed=1)
    assert cfg.impute == 'ridge' and ITRSConfig.paper().impute == 'none'
    model = train_model(X, R, cfg)
    codes = model.features(X)
    leaf_of = model.tree.apply(codes)
    decide = ridge_fill(X, R, cfg.ridge_lam)
    for lid, counts, _means, action in model.tree.leaves():
        rows = leaf_of == lid
        assert np.array_equal(counts, (~np.isnan(R[rows])).sum(axis=0))
        assert action == int(np.argmax(decide[rows].mean(axis=0)))
    # The paper's rule decides on observed means only.
    paper = train_model(X, R, dataclasses.replace(cfg, impute='none'))
    leaf_of = paper.tree.apply(paper.features(X))
    for lid, counts, means, action in paper.tree.leaves():
        if counts.any():
            assert action == int(np.argmax(np.where(counts > 0, means, -np.inf)))


def test_reward_bits_read_the_ridge_model() -> None:
    """Each bit is a predicted reward above its quantile or a predicted difference above 0."""
    from itrs_ros.core.binarisers import make_binariser
    from itrs_ros.core.imputation import RidgeRewards
    rng = np.random.default_rng(7)
    X, R, _ = _sparse(rng, 120, 6, 3, 0.4)
    enc = make_binariser('reward_bits', lam=2.0, levels=3).fit(X, R)
    assert enc.m == 3 * (3 + 3)
    P = RidgeRewards(2.0).fit(X, R).predict(X)
    bits = enc.encode(X).reshape(len(X), 6, 3)
    for a in range(3):                     # predicted rewards against their quartiles
        for k, q in enumerate((0.25, 0.5, 0.75)):
            assert np.array_equal(bits[:, a, k], P[:, a] > np.quantile(P[:, a], q))
    for j, (a, b) in enumerate([(0, 1), (0, 2), (1, 2)]):
        assert np.array_equal(bits[:, 3 + j, 1], P[:, a] > P[:, b])   # the middle one: 0
        assert np.array_equal(bits[:, 3 + j, 0], P[:, a] - P[:, b] > np.quantile(
            P[:, a] - P[:, b], 0.25))
    # The same data give the same bits, whatever the seed.
    assert np.array_equal(make_binariser('reward_bits', lam=2.0, levels=3).fit(
        X, R, seed=99).encode(X), enc.encode(X))


def test_reward_bits_save_load_and_describe(tmp_path) -> None:
    from itrs_ros.core.binarisers import load_binariser, make_binariser
    rng = np.random.default_rng(8)
    X, R, _ = _sparse(rng, 80, 4, 2, 0.5)
    enc = make_binariser('reward_bits', lam=1.0, levels=1).fit(X, R)
    enc.save(tmp_path / 'bits.json')
    back = load_binariser(tmp_path / 'bits.json')
    assert back.kind == 'reward_bits' and np.array_equal(back.encode(X), enc.encode(X))
    for bit in range(enc.m):
        text, w, c = enc.describe(bit)
        assert np.array_equal(X @ w + c > 0, enc.encode(X)[:, bit].astype(bool)) or (
            np.abs(X @ w + c).min() < 1e-9)
        assert 'predicted' in text
    with pytest.raises(RuntimeError, match='not fitted'):
        make_binariser('reward_bits').encode(X)


def test_default_config_and_the_paper_maps() -> None:
    assert ITRSConfig().binariser == 'reward_bits' and ITRSConfig().impute == 'ridge'
    paper = ITRSConfig.paper()
    assert paper.binariser == 'encoder' and paper.impute == 'none'


def _reference_coupled(Z: np.ndarray, R: np.ndarray, lam: float, coupling: float) -> np.ndarray:
    """
    Solve the coupled fit as one augmented least-squares problem, by lstsq.

    B is built from the slopes of independent fits (each by _reference_ridge's
    augmented lstsq); the prior lam * B^-1 (x) I on the stacked slopes becomes the rows
    sqrt(lam) L' of its Cholesky factor, so no normal equations are formed.
    """
    N, d = Z.shape
    n = R.shape[1]
    obs = ~np.isnan(R)
    slopes = []
    for a in range(n):
        o = obs[:, a]
        aug = np.r_[np.c_[Z[o], np.ones(o.sum())],
                    np.c_[np.sqrt(lam) * np.eye(d), np.zeros((d, 1))]]
        slopes.append(np.linalg.lstsq(aug, np.r_[R[o, a], np.zeros(d)], rcond=None)[0][:d])
    B = coupling * np.corrcoef(np.array(slopes)) + (1.0 - coupling) * np.eye(n)
    L = np.linalg.cholesky(np.kron(lam * np.linalg.inv(B), np.eye(d)))   # L L' = prior
    p = d + 1
    rows, rhs = [], []
    for a in range(n):
        o = obs[:, a]
        block = np.zeros((o.sum(), n * p))
        block[:, a * p:a * p + d] = Z[o]
        block[:, a * p + d] = 1.0
        rows.append(block)
        rhs.append(R[o, a])
    prior = np.zeros((n * d, n * p))
    for a in range(n):
        prior[:, a * p:a * p + d] = L.T[:, a * d:(a + 1) * d]
    w = np.linalg.lstsq(np.vstack(rows + [prior]), np.concatenate(rhs + [np.zeros(n * d)]),
                        rcond=None)[0]
    return w.reshape(n, p).T                     # (d + 1, n), the intercept last


def test_coupled_ridge_matches_a_reference_solver() -> None:
    from itrs_ros.core.imputation import RidgeRewards
    rng = np.random.default_rng(11)
    X, R, _ = _sparse(rng, 160, 5, 3, 0.35)
    Z = (X - X.mean(axis=0)) / X.std(axis=0)
    for coupling in (0.5, 0.9):
        model = RidgeRewards(4.0, coupling).fit(X, R)
        assert np.allclose(model.weights, _reference_coupled(Z, R, 4.0, coupling), atol=1e-8)
    # coupling 0 is the independent fit
    assert np.allclose(RidgeRewards(4.0, 0.0).fit(X, R).predict(X),
                       RidgeRewards(4.0).fit(X, R).predict(X))
    with pytest.raises(ValueError, match='coupling'):
        RidgeRewards(4.0, 1.0)


def test_coupling_shares_the_observations_of_like_actions() -> None:
    """Two actions with nearly the same rewards, one observed action per row."""
    from itrs_ros.core.imputation import RidgeRewards
    errors = {0.0: [], 0.9: []}
    for seed in range(12):
        rng = np.random.default_rng([seed, 5])
        X = rng.normal(size=(90, 12))
        w = rng.normal(0.0, 0.05, 12)
        other = rng.normal(0.0, 0.05, 12)
        full = np.c_[X @ w, X @ (w + 0.1 * rng.normal(0.0, 0.05, 12)), X @ other] + 0.5
        noisy = full + rng.normal(0.0, 0.1, full.shape)
        R = np.full_like(noisy, np.nan)
        one = rng.integers(0, 3, 90)
        R[np.arange(90), one] = noisy[np.arange(90), one]
        Xt = rng.normal(size=(400, 12))
        truth = np.c_[Xt @ w, Xt @ (w + 0.1 * rng.normal(0.0, 0.05, 12)), Xt @ other] + 0.5
        for c in errors:
            pred = RidgeRewards(3.0, c).fit(X, R).predict(Xt)
            errors[c].append(np.mean((pred[:, :2] - truth[:, :2]) ** 2))
    assert np.mean(errors[0.9]) < 0.85 * np.mean(errors[0.0])


def test_prediction_spread_matches_the_ridge_posterior() -> None:
    from itrs_ros.core.imputation import RidgeRewards
    rng = np.random.default_rng(12)
    X, R, _ = _sparse(rng, 150, 4, 3, 0.4)
    lam = 2.0
    model = RidgeRewards(lam).fit(X, R)
    Xq = rng.uniform(0.0, 1.0, (7, 4))
    Z = np.c_[(X - X.mean(axis=0)) / X.std(axis=0), np.ones(len(X))]
    Zq = np.c_[(Xq - X.mean(axis=0)) / X.std(axis=0), np.ones(len(Xq))]
    sd = model.predict_sd(Xq)
    for a in range(R.shape[1]):
        o = ~np.isnan(R[:, a])
        pen = lam * np.diag([1.0] * 4 + [0.0])
        w = np.linalg.solve(Z[o].T @ Z[o] + pen, Z[o].T @ R[o, a])
        s2 = np.sum((R[o, a] - Z[o] @ w) ** 2) / (o.sum() - 1)
        ref = np.sqrt(s2 * np.einsum('ip,pq,iq->i', Zq, np.linalg.inv(Z[o].T @ Z[o] + pen), Zq))
        assert np.allclose(sd[:, a], ref, rtol=1e-9)
    # The covariance with a query is its variance there, and that of its own posterior.
    cov = model.predict_cov(Xq, Xq[2])
    assert np.allclose(cov[2], sd[2] ** 2, rtol=1e-9)
    for a in range(R.shape[1]):
        o = ~np.isnan(R[:, a])
        pen = lam * np.diag([1.0] * 4 + [0.0])
        s2 = model.noise_variances()[a]
        ref = s2 * Zq @ np.linalg.inv(Z[o].T @ Z[o] + pen) @ Zq[2]
        assert np.allclose(cov[:, a], ref, rtol=1e-9)
    # More rows of an action: a smaller spread for it at the same query.
    half = RidgeRewards(lam).fit(X[:75], R[:75]).predict_sd(Xq)
    assert np.all(np.median(half, axis=0) > np.median(sd, axis=0))
    # A loaded reward-bits model keeps only its weights: no posterior to read.
    with pytest.raises(RuntimeError, match='posterior'):
        RidgeRewards(lam).predict_sd(Xq)


def test_value_rule_is_the_expected_gain_of_one_observation() -> None:
    # bench.one_per_state's knowledge gradient in closed form against a numerical
    # integral over the reward drawn at x, moving the mean by the posterior's
    # rank-one update.
    from bench.one_per_state import knowledge_gradient, value_action
    from itrs_ros.core.imputation import RidgeRewards
    rng = np.random.default_rng(4)
    X = rng.uniform(0.0, 1.0, (30, 4))
    R = np.full((30, 3), np.nan)        # close actions, noisy rewards, one per state
    one = np.arange(30) % 3
    rows = np.arange(30)
    R[rows, one] = np.clip(0.5 + 0.05 * X[rows, one] + rng.normal(0.0, 0.2, 30), 0.0, 1.0)
    model = RidgeRewards(0.5).fit(X, R)
    x = rng.uniform(0.0, 1.0, 4)
    mu = model.predict(X)
    cov = model.predict_cov(X, x)
    spread = model.noise_variances() + model.predict_sd(x)[0] ** 2
    z = np.linspace(-8.0, 8.0, 4001)
    weight = np.exp(-0.5 * z * z)
    weight /= weight.sum()
    ref = []
    for a in range(3):
        moved = np.repeat(mu[None], z.size, axis=0)
        moved[:, :, a] += np.outer(z, cov[:, a] / np.sqrt(spread[a]))
        ref.append(weight @ moved.max(axis=2).mean(axis=1) - mu.max(axis=1).mean())
    kg = knowledge_gradient(model, x, X)
    assert np.all(kg >= 0.0) and kg.max() > 1e-3
    assert np.allclose(kg, ref, rtol=1e-3, atol=1e-7)
    assert value_action(model, x, X) == int(np.argmax(ref))


def test_a_mirrored_fit_is_the_fit_of_the_states_and_their_mirror_images() -> None:
    from itrs_ros.core.imputation import RidgeRewards
    rng = np.random.default_rng(21)
    X, R, _ = _sparse(rng, 90, 6, 3, 0.3)
    mirror = np.array([2, 1, 0, 5, 4, 3])
    lam = 3.0
    model = RidgeRewards(lam, mirror=mirror).fit(X, R)
    assert np.array_equal(model.n_observed, (~np.isnan(R)).sum(axis=0))   # states, not rows
    # the reference: every state stacked with its mirror image, standardised over both,
    # each copy half an observation (twice the penalty)
    both = np.r_[X, X[:, mirror]]
    Z = (both - both.mean(axis=0)) / both.std(axis=0)
    Zq = (X - both.mean(axis=0)) / both.std(axis=0)
    twice = np.r_[R, R]
    P = model.predict(X)
    for a in range(R.shape[1]):
        o = ~np.isnan(twice[:, a])
        assert np.allclose(P[:, a], _reference_ridge(Z[o], twice[o, a], 2 * lam, Zq), atol=1e-9)
    # the posterior of one observation per state: half the precision of the stacked rows
    sd = model.predict_sd(X[:5])
    for a in range(R.shape[1]):
        o = ~np.isnan(twice[:, a])
        A = np.c_[Z[o], np.ones(o.sum())]
        H = A.T @ A + 2 * lam * np.diag([1.0] * 6 + [0.0])
        w = np.linalg.solve(H, A.T @ twice[o, a])
        s2 = np.sum((twice[o, a] - A @ w) ** 2) / (o.sum() - 1)
        zq = np.c_[Zq[:5], np.ones(5)]
        ref = np.sqrt(2 * s2 * np.einsum('ip,pq,iq->i', zq, np.linalg.inv(H), zq))
        assert np.allclose(sd[:, a], ref, rtol=1e-9)
    # the fitted rewards are symmetric, and those of the unmirrored fit are not
    assert np.allclose(model.predict(X[:, mirror]), P, atol=1e-9)
    plain = RidgeRewards(lam).fit(X, R)
    assert not np.allclose(plain.predict(X[:, mirror]), plain.predict(X), atol=1e-3)
    filled = ridge_fill(X, R, lam, model=model)
    assert np.allclose(filled[np.isnan(R)], np.clip(P, 0.0, 1.0)[np.isnan(R)])
    with pytest.raises(ValueError, match='permute'):
        RidgeRewards(lam, mirror=[0, 0, 1, 2, 3, 4]).fit(X, R)


def test_the_default_reward_model_is_mirrored_on_perception_features_only() -> None:
    from itrs_ros.core.itrs.trainer import reward_model
    from itrs_ros.core.perception import FEATURE_DIM, MIRROR
    rng = np.random.default_rng(22)
    X, R, _ = _sparse(rng, 40, FEATURE_DIM, 4, 0.3)
    assert np.array_equal(reward_model(X, R, ITRSConfig()).mirror, MIRROR)
    assert reward_model(X, R, ITRSConfig(ridge_mirror=False)).mirror is None
    assert not ITRSConfig.paper().ridge_mirror
    assert reward_model(X[:, :6], R, ITRSConfig()).mirror is None   # not the perception layout


def test_reward_bits_mirror_gives_a_state_and_its_mirror_image_the_same_bits() -> None:
    from itrs_ros.core.imputation import RidgeRewards
    from itrs_ros.core.itrs import new_binariser
    from itrs_ros.core.perception import FEATURE_DIM, MIRROR
    rng = np.random.default_rng(23)
    X, R, _ = _sparse(rng, 90, FEATURE_DIM, 4, 0.3)
    cfg = ITRSConfig(reward_bits_mirror=True)
    enc = new_binariser(cfg, FEATURE_DIM).fit(X, R)
    assert np.allclose(enc.model.predict(X),
                       RidgeRewards(cfg.ridge_lam, mirror=MIRROR).fit(X, R).predict(X))
    assert np.array_equal(enc.encode(X[:, MIRROR]), enc.encode(X))
    plain = new_binariser(ITRSConfig(), FEATURE_DIM).fit(X, R)
    assert not np.array_equal(plain.encode(X[:, MIRROR]), plain.encode(X))
    # Other layouts have no mirror to apply.
    assert new_binariser(cfg, 6).fit(X[:, :6], R).model.mirror is None
    assert not ITRSConfig.paper().reward_bits_mirror


def _groups_basis(groups, d: int) -> np.ndarray:
    """(d, G): the unit vector spread evenly over each group."""
    B = np.zeros((d, len(groups)))
    for g, cols in enumerate(groups):
        B[cols, g] = 1.0 / np.sqrt(len(cols))
    return B


def test_a_row_prior_fit_is_the_hierarchical_model_it_states() -> None:
    from itrs_ros.core.imputation import RidgeRewards
    rng = np.random.default_rng(23)
    X, R, _ = _sparse(rng, 70, 9, 3, 0.3)
    groups = [np.arange(0, 4), np.arange(4, 8)]          # column 8 in no group
    lam, s2 = 4.0, 12.0
    model = RidgeRewards(lam, groups=groups, group_prior=s2).fit(X, R)
    Z = (X - X.mean(axis=0)) / X.std(axis=0)
    B = _groups_basis(groups, 9)
    P = model.predict(X)
    sd = model.predict_sd(X[:6])
    # the reference: w = B u + v as unknowns of their own, u ~ N(0, s2 / lam),
    # v ~ N(0, 1 / lam), solved by lstsq on the augmented design [Z, Z B, 1]
    for a in range(3):
        o = ~np.isnan(R[:, a])
        A = np.c_[Z[o], Z[o] @ B, np.ones(o.sum())]
        pen = np.diag([lam] * 9 + [lam / s2] * 2 + [0.0])
        aug = np.r_[A, np.sqrt(pen)]
        w = np.linalg.lstsq(aug, np.r_[R[o, a], np.zeros(12)], rcond=None)[0]
        assert np.allclose(P[:, a], np.c_[Z, Z @ B, np.ones(70)] @ w, atol=1e-9)
        s2_a = np.sum((R[o, a] - A @ w) ** 2) / (o.sum() - 1)
        zq = np.c_[Z[:6], Z[:6] @ B, np.ones(6)]
        ref = np.sqrt(s2_a * np.einsum('ip,pq,iq->i', zq, np.linalg.inv(A.T @ A + pen), zq))
        assert np.allclose(sd[:, a], ref, rtol=1e-7)
    # with the mirror too: the stacked rows against twice the penalty
    mirror = np.array([3, 2, 1, 0, 7, 6, 5, 4, 8])
    both = RidgeRewards(lam, mirror=mirror, groups=groups, group_prior=s2).fit(X, R)
    St = np.r_[X, X[:, mirror]]
    Zs = (St - St.mean(axis=0)) / St.std(axis=0)
    Zq = (X - St.mean(axis=0)) / St.std(axis=0)
    twice = np.r_[R, R]
    for a in range(3):
        o = ~np.isnan(twice[:, a])
        A = np.c_[Zs[o], Zs[o] @ B, np.ones(o.sum())]
        pen = 2 * np.diag([lam] * 9 + [lam / s2] * 2 + [0.0])
        w = np.linalg.lstsq(np.r_[A, np.sqrt(pen)], np.r_[twice[o, a], np.zeros(12)],
                            rcond=None)[0]
        assert np.allclose(both.predict(X)[:, a], np.c_[Zq, Zq @ B, np.ones(70)] @ w, atol=1e-9)
    # no prior on the groups is the plain ridge; the prior moves the fit
    plain = RidgeRewards(lam).fit(X, R).predict(X)
    assert np.allclose(RidgeRewards(lam, groups=groups, group_prior=0.0).fit(X, R).predict(X),
                       plain, atol=1e-12)
    assert not np.allclose(P, plain, atol=1e-3)
    with pytest.raises(ValueError, match='disjoint'):
        RidgeRewards(lam, groups=[[0, 1], [1, 2]], group_prior=1.0)
    with pytest.raises(ValueError, match='group_prior'):
        RidgeRewards(lam, groups=groups, group_prior=-1.0)
    with pytest.raises(ValueError, match='beyond'):
        RidgeRewards(lam, groups=[[0, 9]], group_prior=1.0).fit(X, R)


def test_a_coupled_row_prior_fit_uses_the_product_prior() -> None:
    from itrs_ros.core.imputation import RidgeRewards
    rng = np.random.default_rng(24)
    X, R, _ = _sparse(rng, 80, 6, 2, 0.3)
    groups = [np.arange(0, 3), np.arange(3, 6)]
    lam, s2, c = 2.0, 5.0, 0.8
    model = RidgeRewards(lam, coupling=c, groups=groups, group_prior=s2).fit(X, R)
    single = RidgeRewards(lam, groups=groups, group_prior=s2).fit(X, R)
    C = np.corrcoef(single.weights[:-1].T)
    # prior covariance of the slopes: (c C + (1 - c) I) x (I + s2 B B') / lam
    cov = np.kron(c * C + (1 - c) * np.eye(2),
                  np.eye(6) + s2 * _groups_basis(groups, 6) @ _groups_basis(groups, 6).T) / lam
    prec = np.linalg.inv(cov)
    Z = np.c_[(X - X.mean(axis=0)) / X.std(axis=0), np.ones(80)]
    H = np.zeros((14, 14))
    g = np.zeros(14)
    slopes = np.r_[np.arange(6), 7 + np.arange(6)]
    H[np.ix_(slopes, slopes)] = prec
    for a in range(2):
        o = ~np.isnan(R[:, a])
        H[a * 7:(a + 1) * 7, a * 7:(a + 1) * 7] += Z[o].T @ Z[o]
        g[a * 7:(a + 1) * 7] = Z[o].T @ R[o, a]
    w = np.linalg.solve(H, g).reshape(2, 7).T
    assert np.allclose(model.predict(X), Z @ w, atol=1e-9)


def test_the_depth_row_prior_applies_to_perception_features_only() -> None:
    from itrs_ros.core.imputation import RidgeRewards
    from itrs_ros.core.itrs.trainer import reward_model
    from itrs_ros.core.perception import DEPTH_ROWS, FEATURE_DIM, MIRROR
    rng = np.random.default_rng(25)
    X, R, _ = _sparse(rng, 40, FEATURE_DIM, 4, 0.3)
    model = reward_model(X, R, ITRSConfig(ridge_row_prior=30.0))
    assert model.group_prior == 30.0
    assert [g.tolist() for g in model.groups] == [g.tolist() for g in DEPTH_ROWS]
    assert [sorted(MIRROR[g].tolist()) for g in DEPTH_ROWS] == [g.tolist() for g in DEPTH_ROWS]
    assert np.allclose(reward_model(X, R, ITRSConfig()).predict(X),     # off by default
                       RidgeRewards(10.0, mirror=MIRROR).fit(X, R).predict(X), atol=1e-12)
    assert ITRSConfig().ridge_row_prior == ITRSConfig.paper().ridge_row_prior == 0.0
    assert not np.allclose(model.predict(X), reward_model(X, R, ITRSConfig()).predict(X),
                           atol=1e-3)
    narrow = reward_model(X[:, :6], R, ITRSConfig(ridge_row_prior=30.0))   # not the layout
    assert narrow.groups is None and narrow.group_prior == 0.0
    # the depth rows are the 8 heights of the depth map, row-major
    assert [int(g[0]) for g in DEPTH_ROWS] == list(range(0, 64, 8))
    assert all(np.array_equal(g, np.arange(g[0], g[0] + 8)) for g in DEPTH_ROWS)
