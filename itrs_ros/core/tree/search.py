"""
Search for the optimal sparse tree of :mod:`itrs_ros.core.tree`.

:func:`search` is the numpy reference: a dynamic program over subproblems keyed by
their path literals, with a depth-2 solver from pairwise statistics. The compiled
core in ``itrs_ros/core/tree/_native/treecore.cpp`` (called through :func:`search_native`)
implements the same recursion much faster; the reference stays as the fallback and
as the definition the compiled core is tested against.

Units. Costs here are in "sample units": a leaf l costs
``n_l - score_l + pen`` where, for the reward criterion (paper section "Training with
Sparse Dataset", OSDT objective 1 - value + lam * leaves),
``score_l = n_l * max_a mean_l(a)`` over actions observed in l (0 if none is) and
``pen = lam * N``; dividing a tree's total by N gives ``Tree.objective``. For the
misclassification criterion a leaf costs ``(#labelled - max_a #label a) + pen`` with
``pen = lam * N_labelled``, divided by N_labelled.

Per-sample statistic (additive, so children follow by subtraction), K = 2n + 1:
``[r_a * observed_a for a] + [observed_a for a] + [1]``; for misclassification the
first n entries are the one-hot label and the middle n are zero.
"""

from __future__ import annotations

from dataclasses import dataclass
import time
from typing import Optional, Union

import numpy as np

REWARD = 0
MISCLASSIFICATION = 1

# A tree structure: ``None`` is a leaf, ``(feature, if_0, if_1)`` a split.
Structure = Union[None, tuple]


@dataclass
class SearchResult:
    structure: Structure
    cost: float          # in sample units, see module docstring
    lower_bound: float   # valid lower bound on the optimal cost, same units
    optimal: bool


def sample_statistics(R: np.ndarray, mode: int, labels: Optional[np.ndarray] = None) -> np.ndarray:
    """Compute the (N, 2n+1) per-sample statistic described in the module docstring."""
    N, n = R.shape
    W = np.zeros((N, 2 * n + 1), dtype=np.float64)
    if mode == REWARD:
        observed = ~np.isnan(R)
        W[:, :n] = np.where(observed, R, 0.0)
        W[:, n:2 * n] = observed
    else:
        assert labels is not None
        has = labels >= 0
        W[np.nonzero(has)[0], labels[has]] = 1.0
    W[:, 2 * n] = 1.0
    return W


def leaf_cost(S: np.ndarray, n: int, mode: int, pen: float) -> np.ndarray:
    """Leaf cost for statistic vectors S (..., 2n+1), in sample units."""
    cnt = S[..., 2 * n]
    w = S[..., :n]
    if mode == MISCLASSIFICATION:
        return w.sum(axis=-1) - w.max(axis=-1) + pen
    m = S[..., n:2 * n]
    # Counts are sums of 0/1 (exact in float64); > 0.5 avoids any rounding question.
    seen = m > 0.5
    with np.errstate(divide='ignore', invalid='ignore'):
        mean = np.where(seen, w / np.where(seen, m, 1.0), -np.inf)
    best = mean.max(axis=-1)
    score = cnt * np.where(np.isfinite(best), best, 0.0)
    return cnt - score + pen


def per_sample_value_bound(R: np.ndarray, mode: int) -> np.ndarray:
    """
    b_i such that the score of ANY tree on a set S is <= sum_{i in S} b_i.

    Equivalently its error part is >= sum_{i in S} (1 - b_i), the "slack" used by
    every bound of the search.

    Why it holds with missing rewards (the usual per-sample bound, b_i = max observed
    reward of i, does not: a leaf credits its mean to samples that never observed the
    action): in a leaf l choosing action a,
    n_l * mean_l(a) = sum_{i in l, i observes a} r_ia + sum_{i in l, i does not} mean_l(a).
    Each term of the first sum is <= u_i, the largest observed reward of sample i;
    each term of the second is <= M_a, the largest observed reward of a anywhere.
    So a sample contributes at most b_i = max(u_i, max over its unobserved actions a
    of M_a) (u_i for a fully observed sample), whatever leaf it lands in and
    whatever action that leaf takes, and the bound adds up over leaves. Actions
    never observed can never be chosen and do not count.
    Misclassification: the error is only known to be >= 0, so b_i = 1.
    """
    N = R.shape[0]
    if mode == MISCLASSIFICATION:
        return np.ones(N)
    observed = ~np.isnan(R)
    filled = np.where(observed, R, -np.inf)
    u = filled.max(axis=1)                      # -inf for a sample with nothing observed
    M = filled.max(axis=0)                      # -inf for an action never observed
    extrapolated = np.where(observed, -np.inf, M[None, :]).max(axis=1)
    b = np.maximum(u, extrapolated)
    return np.where(np.isfinite(b), b, 0.0)     # nothing observed at all: value 0


class _Deadline(Exception):
    pass


class _Search:
    def __init__(self, X: np.ndarray, W: np.ndarray, n: int, mode: int, pen: float,
                 slack: np.ndarray, deadline: Optional[float]) -> None:
        self.X = X.astype(np.float64)
        self.W = W
        self.n = n
        self.mode = mode
        self.pen = pen
        self.slack = slack              # per-sample error lower bound 1 - b_i
        self.deadline = deadline
        self.memo: dict = {}
        self.timed_out = False

    def _check(self) -> None:
        if self.deadline is not None and time.monotonic() > self.deadline:
            self.timed_out = True
            raise _Deadline

    def solve(self, rows: np.ndarray, depth: int, key: frozenset) -> tuple[float, Structure]:
        memo_key = (key, depth)
        hit = self.memo.get(memo_key)
        if hit is not None:
            return hit
        self._check()
        Ws = self.W[rows]
        tot = Ws.sum(axis=0)
        best_cost = float(leaf_cost(tot, self.n, self.mode, self.pen))
        best: Structure = None
        if depth >= 1 and rows.size >= 2 and self.X.shape[1] > 0:
            Xs = self.X[rows]
            if depth == 1:
                one = Xs.T @ Ws                       # (m, K): child x_f = 1
                zero = tot[None, :] - one
                ok = (one[:, -1] > 0.5) & (zero[:, -1] > 0.5)
                c = (leaf_cost(one, self.n, self.mode, self.pen)
                     + leaf_cost(zero, self.n, self.mode, self.pen))
                c = np.where(ok, c, np.inf)
                f = int(np.argmin(c))
                if c[f] < best_cost:
                    best_cost, best = float(c[f]), (f, None, None)
            elif depth == 2:
                best_cost, best = self._depth2(Xs, Ws, tot, best_cost, best)
            else:
                for f in range(self.X.shape[1]):
                    col = Xs[:, f] > 0.5
                    r1, r0 = rows[col], rows[~col]
                    if r1.size == 0 or r0.size == 0:
                        continue
                    c0, s0 = self.solve(r0, depth - 1, key | {(f, 0)})
                    c1, s1 = self.solve(r1, depth - 1, key | {(f, 1)})
                    if c0 + c1 < best_cost:
                        best_cost, best = c0 + c1, (f, s0, s1)
        self.memo[memo_key] = (best_cost, best)
        return best_cost, best

    def _depth2(self, Xs: np.ndarray, Ws: np.ndarray, tot: np.ndarray,
                best_cost: float, best: Structure) -> tuple[float, Structure]:
        n, mode, pen = self.n, self.mode, self.pen
        # Pairwise statistics P[h, k] = sum_i x_ih x_ik w_i; the diagonal is x_h = 1.
        P = np.einsum('ih,ik,ie->hke', Xs, Xs, Ws, optimize=True)
        d = np.einsum('hhe->he', P)                      # (m, K) x_h = 1
        q11 = P
        q10 = d[:, None, :] - P                          # x_h = 1, x_k = 0
        q01 = d[None, :, :] - P                          # x_h = 0, x_k = 1
        q00 = tot[None, None, :] - d[:, None, :] - d[None, :, :] + P
        inf = np.inf

        def pair_cost(a: np.ndarray, b: np.ndarray) -> np.ndarray:
            ok = (a[..., -1] > 0.5) & (b[..., -1] > 0.5)
            return np.where(ok, leaf_cost(a, n, mode, pen) + leaf_cost(b, n, mode, pen), inf)

        # Best depth-1 subtree on each side of root h: leaf, or split on k.
        right_split = pair_cost(q11, q10)                # side x_h = 1, split on k
        left_split = pair_cost(q01, q00)                 # side x_h = 0, split on k
        right_leaf = leaf_cost(d, n, mode, pen)
        left_leaf = leaf_cost(tot[None, :] - d, n, mode, pen)
        kr = np.argmin(right_split, axis=1)
        kl = np.argmin(left_split, axis=1)
        m = Xs.shape[1]
        idx = np.arange(m)
        rs, ls = right_split[idx, kr], left_split[idx, kl]
        right = np.minimum(right_leaf, rs)
        left = np.minimum(left_leaf, ls)
        ok = (d[:, -1] > 0.5) & ((tot[-1] - d[:, -1]) > 0.5)
        total = np.where(ok, left + right, inf)
        h = int(np.argmin(total))
        if total[h] < best_cost:
            s0 = (int(kl[h]), None, None) if ls[h] < left_leaf[h] else None
            s1 = (int(kr[h]), None, None) if rs[h] < right_leaf[h] else None
            return float(total[h]), (h, s0, s1)
        return best_cost, best


def search_native(X: np.ndarray, W: np.ndarray, n: int, mode: int, pen: float, max_depth: int,
                  slack: np.ndarray, time_limit: Optional[float],
                  kernel4_max_mb: int = 512) -> Optional[SearchResult]:
    """Run the same search in the compiled core; None when the core is unavailable."""
    from itrs_ros.core.tree import native
    if X.shape[1] > 65535:       # the core stores feature indices as 16-bit
        return None
    lib = native.load()
    if lib is None:
        return None
    import ctypes
    N, m = X.shape
    Xc = np.ascontiguousarray(X, dtype=np.uint8)
    Wc = np.ascontiguousarray(np.column_stack([W, slack]), dtype=np.float64)
    cap = 2 ** (max_depth + 1) - 1 if max_depth < 20 else 2 * N + 1
    out = np.empty(min(cap, 2 * N + 1), dtype=np.int32)
    out_len = ctypes.c_int(0)
    cost = ctypes.c_double(0.0)
    lb = ctypes.c_double(0.0)
    status = lib.itrs_tree_search(
        N, m, n, Xc.ctypes.data, Wc.ctypes.data, mode, pen, max_depth,
        -1.0 if time_limit is None else float(time_limit), kernel4_max_mb,
        out.ctypes.data, out.size, ctypes.byref(out_len), ctypes.byref(cost), ctypes.byref(lb))
    if status < 0:
        raise RuntimeError(f'tree core returned status {status}')
    code = out[:out_len.value].tolist()
    pos = 0

    def build() -> Structure:
        nonlocal pos
        f = code[pos]
        pos += 1
        if f < 0:
            return None
        a = build()
        b = build()
        return (f, a, b)

    structure = build()
    return SearchResult(structure, cost.value, lb.value, status == 1)


def search(X: np.ndarray, W: np.ndarray, n: int, mode: int, pen: float, max_depth: int,
           slack: np.ndarray, deadline: Optional[float]) -> SearchResult:
    """
    Optimal tree by the reference DP; on deadline the best complete tree seen so far.

    On a time-out the root is re-assembled from the root splits fully solved before
    the deadline; the lower bound is min(leaf, solved splits, bound for unsolved
    splits), where any unsolved split costs at least sum(1 - b_i) + 2 * pen (two
    leaves at least, per-sample bound of :func:`per_sample_value_bound`; ``slack`` is
    1 - b_i).
    """
    s = _Search(X, W, n, mode, pen, slack, deadline)
    N = X.shape[0]
    rows = np.arange(N)
    try:
        cost, structure = s.solve(rows, max_depth, frozenset())
        return SearchResult(structure, cost, cost, True)
    except _Deadline:
        pass
    tot = W.sum(axis=0)
    best_cost = float(leaf_cost(tot, n, mode, pen))
    best: Structure = None
    unsolved_lb = float(s.slack.sum()) + 2 * pen
    lb = best_cost
    if max_depth >= 1:
        for f in range(X.shape[1]):
            col = X[:, f] > 0.5
            if col.all() or not col.any():
                continue
            k0 = ((frozenset({(f, 0)}), max_depth - 1))
            k1 = ((frozenset({(f, 1)}), max_depth - 1))
            if k0 in s.memo and k1 in s.memo:
                c = s.memo[k0][0] + s.memo[k1][0]
                lb = min(lb, c)
                if c < best_cost:
                    best_cost, best = c, (f, s.memo[k0][1], s.memo[k1][1])
            else:
                lb = min(lb, unsolved_lb)
    return SearchResult(best, best_cost, min(lb, best_cost), False)
