"""
Missing rewards filled in by a reward model, for the tree's decisions (beyond the paper).

Section VI.B of the paper trains the tree on the sparse dataset as it is: a leaf's
value for action a is the mean of a's observed rewards in the leaf. When a state
carries one observed reward out of n (``sample_rule='one'``), each leaf decides on the
few states where each action happened to be run. A ridge regression per action on the
feature vector x shares those observations across all states of D (the direct method
of off-policy learning), and the tree is searched, and its leaf actions chosen, on the
observed rewards with only the missing ones filled in.

An observed reward is one draw of the state's outcome; the policy's tree can decide
on the model's prediction in its place, or on a blend of the two
(``observed_weight`` w: w r + (1 - w) r_hat), so that a leaf's choice between two
close actions rests on the fit to all of D rather than on the few draws in the leaf.

NUSE never reads a filled value: the leaf statistics (tau_i,t, r_hat_i,t) that its
bounds rest on stay the observed ones (``Tree.refit_leaves(..., decide=...)``).

No ROS imports.
"""

from __future__ import annotations

import numpy as np

IMPUTE_RULES = ('none', 'ridge')


def _as_pair(X: np.ndarray, R: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    X = np.asarray(X, dtype=float)
    R = np.asarray(R, dtype=float)
    if X.ndim != 2 or R.ndim != 2 or X.shape[0] != R.shape[0]:
        raise ValueError(f'X (N, d) and R (N, n) must share N, got {X.shape} and {R.shape}')
    return X, R


class RidgeRewards:
    """
    One ridge regression per action: reward ~ standardised x plus an intercept.

    Each action is fitted on the rows where it was observed; the intercept is not
    penalised, so a heavy penalty shrinks every prediction to the action's observed
    mean. The standardisation uses every row of X. An action observed on no row
    predicts the mean of every observed reward (0.5 if none).

    ``coupling`` = c in [0, 1) couples the actions (a multi-task ridge, empirical
    Bayes): the slope vectors get the Gaussian prior N(0, B (x) I / lam) with
    B = c C + (1 - c) I, C the correlation of the slopes fitted independently. With
    one observed action per state, two actions with like rewards (sweep and
    sweep_long here) then share their observations. c = 0 is the independent fit.

    ``mirror``, a permutation of x's columns, is a symmetry of the rewards: x[mirror] is
    the state seen mirrored, with the same reward for every action (the trailer and its
    actions are symmetric left to right: ``perception.MIRROR``). Each state is then one
    observation seen both ways, half of it as seen and half mirrored (the stacked rows
    against twice the penalty, and the posterior of one observation per state), so
    each weight learns from the rows of its mirror cell too; ``n_observed`` still
    counts the states.

    ``groups``, disjoint sets of x's columns, and ``group_prior`` = s^2 >= 0 give the
    slopes a shared part per group: on the standardised inputs, w = sum_g u_g b_g + v
    with b_g the unit vector spread evenly over group g, u_g ~ N(0, s^2 / lam) and
    v ~ N(0, I / lam). The penalty is then lam (I + s^2 sum_g b_g b_g')^-1
    = lam (I - s^2 / (1 + s^2) sum_g b_g b_g'), and s^2 = 0 is the plain ridge. For
    the depth map, the groups are its rows (``perception.DEPTH_ROWS``): an action
    works on a horizontal slab of the wall, so the cells of one height share much of
    their effect.
    """

    def __init__(self, lam: float, coupling: float = 0.0, mirror=None,
                 groups=None, group_prior: float = 0.0) -> None:
        if not lam > 0:
            raise ValueError(f'lam must be > 0, got {lam!r}')
        if not 0.0 <= coupling < 1.0:
            raise ValueError(f'coupling must be in [0, 1), got {coupling!r}')
        if not group_prior >= 0.0:
            raise ValueError(f'group_prior must be >= 0, got {group_prior!r}')
        self.lam = float(lam)
        self.coupling = float(coupling)
        self.mirror = None if mirror is None else np.asarray(mirror, dtype=np.int64)
        self.groups = None if groups is None else [np.asarray(g, dtype=np.int64) for g in groups]
        self.group_prior = float(group_prior)
        if self.groups is not None:
            flat = np.concatenate(self.groups) if self.groups else np.zeros(0, np.int64)
            if flat.size != np.unique(flat).size or any(g.size == 0 for g in self.groups):
                raise ValueError('groups must be non-empty and disjoint')
        self.x_mean: np.ndarray | None = None
        self.x_scale: np.ndarray | None = None
        self.weights: np.ndarray | None = None      # (d + 1, n), the intercept last
        self.n_observed: np.ndarray | None = None   # (n,) states each action was observed on
        self._normal: tuple | None = None           # what the posterior is computed from
        self._spread: np.ndarray | None = None      # (n, d + 1, d + 1) sigma_a^2 H^-1_aa

    def fit(self, X: np.ndarray, R: np.ndarray) -> 'RidgeRewards':
        X, R = _as_pair(X, R)
        self.n_observed = (~np.isnan(R)).sum(axis=0)           # states, not stacked rows
        if self.mirror is not None:
            if sorted(self.mirror.tolist()) != list(range(X.shape[1])):
                raise ValueError(f'mirror must permute the {X.shape[1]} columns of X')
            X, R = np.r_[X, X[:, self.mirror]], np.r_[R, R]
        observed = ~np.isnan(R)
        self.x_mean = X.mean(axis=0) if X.shape[0] else np.zeros(X.shape[1])
        sd = X.std(axis=0) if X.shape[0] else np.ones(X.shape[1])
        self.x_scale = np.where(sd > 1e-12, sd, 1.0)
        Z = self._design(X)
        p, n = Z.shape[1], R.shape[1]
        # A state and its mirror image are one observation, half of it each: the
        # stacked rows against twice the penalty.
        penalty = self.lam * self._copies() * self._slope_penalty(p)
        fallback = float(R[observed].mean()) if observed.any() else 0.5
        self.weights = np.zeros((p, n))
        blocks = []                                  # Z_a' Z_a of the observed rows
        for a in range(n):
            o = observed[:, a]
            A = Z[o]
            blocks.append(A.T @ A)
            if not o.any():
                self.weights[-1, a] = fallback
                continue
            self.weights[:, a] = np.linalg.solve(blocks[a] + penalty, A.T @ R[o, a])
        H = self._coupled_normal_matrix(blocks, observed.sum(axis=0), penalty)
        if H is not None:
            g = np.concatenate([Z[observed[:, a]].T @ R[observed[:, a], a] for a in range(n)])
            self.weights = np.linalg.solve(H, g).reshape(n, p).T
        # The posterior is computed on the first predict_sd: the fill never needs it.
        self._spread = None
        self._normal = (self._residual_variances(Z, R, observed), blocks, penalty, H)
        return self

    def _coupled_normal_matrix(self, blocks: list[np.ndarray], rows: np.ndarray,
                               penalty: np.ndarray) -> np.ndarray | None:
        """Return the joint normal matrix of the coupled fit (None: the fit stays independent)."""
        n = len(blocks)
        if self.coupling == 0.0 or n < 2 or np.any(rows < 2):
            return None
        with np.errstate(invalid='ignore', divide='ignore'):
            C = np.corrcoef(self.weights[:-1].T)
        if not np.all(np.isfinite(C)):
            return None                              # a constant slope vector: no coupling
        B = self.coupling * C + (1.0 - self.coupling) * np.eye(n)
        p = blocks[0].shape[0]
        # The independent fit's penalty, correlated across actions by B; the intercepts
        # stay unpenalised (their rows of the penalty are zero).
        H = np.kron(np.linalg.inv(B), penalty)
        for a in range(n):
            H[a * p:(a + 1) * p, a * p:(a + 1) * p] += blocks[a]
        return H

    def _residual_variances(self, Z: np.ndarray, R: np.ndarray,
                            observed: np.ndarray) -> np.ndarray:
        """sigma_a^2 of each action: its residual variance, that of all rewards below 3 rows."""
        all_obs = R[observed]
        prior_var = float(all_obs.var()) if all_obs.size > 1 else 0.25
        out = np.full(R.shape[1], prior_var)
        for a in range(R.shape[1]):
            o = observed[:, a]
            if o.sum() >= 3:
                resid = R[o, a] - Z[o] @ self.weights[:, a]
                out[a] = float(resid @ resid) / (o.sum() - 1)
        return out

    def _posterior_spread(self) -> np.ndarray:
        """sigma_a^2 times the weights' posterior covariance block of each action."""
        variances, blocks, penalty, H = self._fitted_normal()
        p, n = penalty.shape[0], len(blocks)
        joint = None if H is None else _inverse(H)
        copies = self._copies()          # the posterior of one observation per state
        out = np.zeros((n, p, p))
        for a in range(n):
            cov = (joint[a * p:(a + 1) * p, a * p:(a + 1) * p] if joint is not None
                   else _inverse(blocks[a] + penalty))
            out[a] = copies * variances[a] * cov
        return out

    def _slope_penalty(self, p: int) -> np.ndarray:
        """Return the (p, p) prior precision of the weights per unit lam; the intercept's is 0."""
        P = np.eye(p)
        P[-1, -1] = 0.0
        if self.groups and self.group_prior > 0.0:
            if int(np.concatenate(self.groups).max()) >= p - 1:
                raise ValueError(f'groups name columns beyond the {p - 1} of X')
            shrink = self.group_prior / (1.0 + self.group_prior)
            for g in self.groups:
                P[np.ix_(g, g)] -= shrink / g.size          # b_g b_g' = 1/|g| on g x g
        return P

    def _copies(self) -> float:
        return 1.0 if self.mirror is None else 2.0

    def _design(self, X: np.ndarray) -> np.ndarray:
        return np.c_[(X - self.x_mean) / self.x_scale, np.ones(X.shape[0])]

    def predict(self, X: np.ndarray) -> np.ndarray:
        """Return the predicted reward of every action (N, n), not clipped."""
        if self.weights is None:
            raise RuntimeError('RidgeRewards is not fitted: call fit()')
        return self._design(np.atleast_2d(np.asarray(X, dtype=float))) @ self.weights

    def predict_sd(self, X: np.ndarray) -> np.ndarray:
        """
        Return the standard deviation of each prediction (N, n) under the fit's posterior.

        sigma_a * sqrt(z' H_aa^-1 z), sigma_a^2 the residual variance of action a on its
        observed rows (the variance of every observed reward below 3 rows).
        """
        spread = self._spreads()
        Z = self._design(np.atleast_2d(np.asarray(X, dtype=float)))
        return np.sqrt(np.maximum(np.einsum('ip,apq,iq->ia', Z, spread, Z), 0.0))

    def predict_cov(self, X: np.ndarray, x: np.ndarray) -> np.ndarray:
        """
        Return the posterior covariance of each prediction at X with the one at x (N, n).

        sigma_a^2 z_i' H_aa^-1 z; at X = x it is predict_sd(x)^2. It says how much a
        reward of action a observed at x would move a's prediction at each row of X.
        """
        spread = self._spreads()
        Z = self._design(np.atleast_2d(np.asarray(X, dtype=float)))
        z = self._design(np.atleast_2d(np.asarray(x, dtype=float)))[0]
        return np.einsum('ip,apq,q->ia', Z, spread, z)

    def _spreads(self) -> np.ndarray:
        if self._spread is None:
            self._spread = self._posterior_spread()
        return self._spread

    def _fitted_normal(self) -> tuple:
        if self._normal is None:
            raise RuntimeError('RidgeRewards has no posterior: call fit() (a loaded '
                               'model keeps only its weights)')
        return self._normal

    def noise_variances(self) -> np.ndarray:
        """Return sigma_a^2 of each action (n,): the variance of one observed reward."""
        return self._fitted_normal()[0].copy()

    def raw_weights(self) -> tuple[np.ndarray, np.ndarray]:
        """Return (W, b): the predictions as X @ W + b on the raw, unstandardised inputs."""
        if self.weights is None:
            raise RuntimeError('RidgeRewards is not fitted: call fit()')
        W = self.weights[:-1] / self.x_scale[:, None]
        return W, self.weights[-1] - self.x_mean @ W


def _inverse(A: np.ndarray) -> np.ndarray:
    try:
        return np.linalg.inv(A)
    except np.linalg.LinAlgError:              # an action never observed: no intercept data
        return np.linalg.pinv(A)


def ridge_fill(X: np.ndarray, R: np.ndarray, lam: float, coupling: float = 0.0,
               model: RidgeRewards | None = None, observed_weight: float = 1.0) -> np.ndarray:
    """
    Return R with every NaN replaced by the :class:`RidgeRewards` prediction.

    Predictions are clipped to [0, 1], the reward range. An observed entry r becomes
    w r + (1 - w) r_hat, w = ``observed_weight`` in [0, 1]: with w = 1 it is returned
    unchanged, with w = 0 every entry is the prediction. A given ``model`` must already
    be fitted on (X, R); it is used as it is.
    """
    X, R = _as_pair(X, R)
    if not fill_changes(R, observed_weight):
        return R.copy()
    if model is None:
        model = RidgeRewards(lam, coupling).fit(X, R)
    predicted = np.clip(model.predict(X), 0.0, 1.0)
    w = float(observed_weight)
    # With w = 1 the blend is r itself, exactly (r * 1 + 0).
    return np.where(np.isnan(R), predicted, w * R + (1.0 - w) * predicted)


def fill_changes(R: np.ndarray, observed_weight: float = 1.0) -> bool:
    """Return True when :func:`ridge_fill` changes R: a reward missing, or w below 1."""
    w = float(observed_weight)
    if not 0.0 <= w <= 1.0:
        raise ValueError(f'observed_weight must be in [0, 1], got {observed_weight!r}')
    return w < 1.0 or bool(np.isnan(R).any())


def decision_rewards(X: np.ndarray, R: np.ndarray, rule: str, lam: float,
                     coupling: float = 0.0, model: RidgeRewards | None = None,
                     observed_weight: float = 1.0) -> np.ndarray:
    """Return the rewards the tree decides on: R itself ('none') or R filled ('ridge')."""
    if rule == 'none':
        return np.asarray(R, dtype=float)
    if rule == 'ridge':
        return ridge_fill(X, R, lam, coupling, model, observed_weight)
    raise ValueError(f'impute must be one of {IMPUTE_RULES}, got {rule!r}')
