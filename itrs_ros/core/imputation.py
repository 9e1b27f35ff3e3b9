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


def ridge_fill(X: np.ndarray, R: np.ndarray, lam: float) -> np.ndarray:
    """
    Return R with every NaN replaced by a ridge prediction of that action's reward.

    One regression per action on the standardised columns of X plus an unpenalised
    intercept, fitted on the rows where the action was observed; predictions are
    clipped to [0, 1], the reward range. Observed entries are returned unchanged. An
    action observed on no row gets the mean of every observed reward (0.5 if none).
    """
    X = np.asarray(X, dtype=float)
    R = np.asarray(R, dtype=float)
    if X.ndim != 2 or R.ndim != 2 or X.shape[0] != R.shape[0]:
        raise ValueError(f'X (N, d) and R (N, n) must share N, got {X.shape} and {R.shape}')
    if not lam > 0:
        raise ValueError(f'lam must be > 0, got {lam!r}')
    observed = ~np.isnan(R)
    out = R.copy()
    if observed.all() or R.shape[0] == 0:
        return out
    mu = X.mean(axis=0)
    sd = X.std(axis=0)
    Z = np.c_[(X - mu) / np.where(sd > 1e-12, sd, 1.0), np.ones(X.shape[0])]
    penalty = lam * np.eye(Z.shape[1])
    penalty[-1, -1] = 0.0
    fallback = float(R[observed].mean()) if observed.any() else 0.5
    for a in range(R.shape[1]):
        o = observed[:, a]
        if o.all():
            continue
        if not o.any():
            out[:, a] = fallback
            continue
        A = Z[o]
        w = np.linalg.solve(A.T @ A + penalty, A.T @ R[o, a])
        out[~o, a] = np.clip(Z[~o] @ w, 0.0, 1.0)
    return out


def decision_rewards(X: np.ndarray, R: np.ndarray, rule: str, lam: float) -> np.ndarray:
    """Return the rewards the tree decides on: R itself ('none') or R filled ('ridge')."""
    if rule == 'none':
        return np.asarray(R, dtype=float)
    if rule == 'ridge':
        return ridge_fill(X, R, lam)
    raise ValueError(f'impute must be one of {IMPUTE_RULES}, got {rule!r}')
