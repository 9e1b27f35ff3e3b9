"""
Missing rewards filled in by a reward model, for the tree's decisions (beyond the paper).

Section VI.B of the paper trains the tree on the sparse dataset as it is: a leaf's
value for action a is the mean of a's observed rewards in the leaf. When a state
carries one observed reward out of n (``sample_rule='one'``), each leaf decides on the
few states where each action happened to be run. A ridge regression per action on the
feature vector x shares those observations across all states of D (the direct method
of off-policy learning), and the tree is searched, and its leaf actions chosen, on the
observed rewards with only the missing ones filled in.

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
    """

    def __init__(self, lam: float) -> None:
        if not lam > 0:
            raise ValueError(f'lam must be > 0, got {lam!r}')
        self.lam = float(lam)
        self.x_mean: np.ndarray | None = None
        self.x_scale: np.ndarray | None = None
        self.weights: np.ndarray | None = None      # (d + 1, n), the intercept last

    def fit(self, X: np.ndarray, R: np.ndarray) -> 'RidgeRewards':
        X, R = _as_pair(X, R)
        observed = ~np.isnan(R)
        self.x_mean = X.mean(axis=0) if X.shape[0] else np.zeros(X.shape[1])
        sd = X.std(axis=0) if X.shape[0] else np.ones(X.shape[1])
        self.x_scale = np.where(sd > 1e-12, sd, 1.0)
        Z = self._design(X)
        penalty = self.lam * np.eye(Z.shape[1])
        penalty[-1, -1] = 0.0
        fallback = float(R[observed].mean()) if observed.any() else 0.5
        self.weights = np.zeros((Z.shape[1], R.shape[1]))
        for a in range(R.shape[1]):
            o = observed[:, a]
            if not o.any():
                self.weights[-1, a] = fallback
                continue
            A = Z[o]
            self.weights[:, a] = np.linalg.solve(A.T @ A + penalty, A.T @ R[o, a])
        return self

    def _design(self, X: np.ndarray) -> np.ndarray:
        return np.c_[(X - self.x_mean) / self.x_scale, np.ones(X.shape[0])]

    def predict(self, X: np.ndarray) -> np.ndarray:
        """Return the predicted reward of every action (N, n), not clipped."""
        if self.weights is None:
            raise RuntimeError('RidgeRewards is not fitted: call fit()')
        return self._design(np.atleast_2d(np.asarray(X, dtype=float))) @ self.weights

    def raw_weights(self) -> tuple[np.ndarray, np.ndarray]:
        """Return (W, b): the predictions as X @ W + b on the raw, unstandardised inputs."""
        if self.weights is None:
            raise RuntimeError('RidgeRewards is not fitted: call fit()')
        W = self.weights[:-1] / self.x_scale[:, None]
        return W, self.weights[-1] - self.x_mean @ W


def ridge_fill(X: np.ndarray, R: np.ndarray, lam: float) -> np.ndarray:
    """
    Return R with every NaN replaced by the :class:`RidgeRewards` prediction.

    Predictions are clipped to [0, 1], the reward range; observed entries are returned
    unchanged.
    """
    model = RidgeRewards(lam)
    X, R = _as_pair(X, R)
    missing = np.isnan(R)
    if not missing.any():
        return R.copy()
    filled = np.clip(model.fit(X, R).predict(X), 0.0, 1.0)
    return np.where(missing, filled, R)


def decision_rewards(X: np.ndarray, R: np.ndarray, rule: str, lam: float) -> np.ndarray:
    """Return the rewards the tree decides on: R itself ('none') or R filled ('ridge')."""
    if rule == 'none':
        return np.asarray(R, dtype=float)
    if rule == 'ridge':
        return ridge_fill(X, R, lam)
    raise ValueError(f'impute must be one of {IMPUTE_RULES}, got {rule!r}')
