"""
Optimal sparse decision trees for reward-sensitive classification with missing rewards.

The paper (section "Training with Sparse Dataset") trains OSDT (Hu, Rudin and Seltzer,
"Optimal Sparse Decision Trees", 2019) with the average empirical reward in place of
the misclassification error, on a dataset where each state has rewards for only
some actions. Here, for binary features X (N, m) and rewards R (N, n) in [0, 1] with
NaN where an action was not simulated:

- a leaf l picks the action with the highest mean observed reward among its samples
  (only actions observed in l qualify; ties go to the lowest index; a leaf where
  nothing is observed has value 0 and action 0);
- value(T) = (1/N) sum_l N_l * max_a rhat_l(a);
- objective(T) = 1 - value(T) + lam * (number of leaves)   (OSDT's regularised risk).

:func:`fit` returns a tree minimising the objective within a depth limit, proven
optimal unless a time limit stops it first (then ``optimal`` is False and
``lower_bound`` is a valid lower bound on the optimum). ``criterion=
'misclassification'`` is the paper's ablation baseline (section VII.C): each sample is
labelled with the argmax of its observed rewards and the leaf takes the majority label.

The search itself lives in :mod:`itrs_ros.core.tree.search` (numpy reference) and the
compiled core (built by setup.py, loaded by :mod:`itrs_ros.core.tree.native`); this
module is the front.
"""

from __future__ import annotations

from dataclasses import dataclass, field
import json
import logging
import math
from pathlib import Path
import time
from typing import Any, Iterator, Optional, Union

from itrs_ros.core.tree import search as tree_search
from itrs_ros.core.tree.search import MISCLASSIFICATION, REWARD, Structure
import numpy as np

FORMAT_VERSION = 1

_log = logging.getLogger(__name__)
_fallback_announced = False


def _announce_fallback(reason: Optional[str]) -> None:
    # Once per process: a job fits thousands of trees, and the reason does not change.
    global _fallback_announced
    if not _fallback_announced:
        _fallback_announced = True
        _log.warning('the compiled tree core is unavailable, using the (much slower) numpy '
                     'search: %s', reason)


CRITERIA = {'reward': REWARD, 'misclassification': MISCLASSIFICATION}


# ----------------------------------------------------------------------------- checks

def _check_X(X: Any, name: str = 'X') -> np.ndarray:
    X = np.asarray(X)
    if X.ndim != 2:
        raise ValueError(f'{name} must be a 2-D array (N, m), got shape {X.shape}')
    if X.dtype == bool:
        return X
    if not np.issubdtype(X.dtype, np.number):
        raise ValueError(f'{name} must be numeric or bool, got dtype {X.dtype}')
    bad = (X != 0) & (X != 1)
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise ValueError(f'{name} must be binary (0/1); {name}[{i}, {j}] = {X[i, j]!r}')
    return X.astype(bool)


def _check_R(R: Any, N: int) -> np.ndarray:
    R = np.asarray(R, dtype=np.float64)
    if R.ndim != 2:
        raise ValueError(f'R must be a 2-D array (N, n), got shape {R.shape}')
    if R.shape[0] != N:
        raise ValueError(f'R has {R.shape[0]} rows but X has {N} (shape {R.shape})')
    if R.shape[1] < 1:
        raise ValueError(f'R must have at least one action column, got shape {R.shape}')
    bad = ~np.isnan(R) & ((R < 0) | (R > 1) | ~np.isfinite(R))
    if bad.any():
        i, j = np.argwhere(bad)[0]
        raise ValueError(f'R must be in [0, 1] or NaN; R[{i}, {j}] = {R[i, j]!r}')
    return R


def argmax_labels(R: np.ndarray) -> np.ndarray:
    """Label of each sample: argmax of its observed rewards (lowest index on ties), -1 if none."""
    observed = ~np.isnan(R)
    filled = np.where(observed, R, -np.inf)
    labels = np.argmax(filled, axis=1)
    labels[~observed.any(axis=1)] = -1
    return labels


# ------------------------------------------------------------------------------ tree

@dataclass(eq=False)
class _Node:
    feature: int = -1              # >= 0 for a split
    if_0: Optional['_Node'] = None  # branch taken when x[feature] == 0
    if_1: Optional['_Node'] = None
    leaf_id: int = -1
    action: int = 0
    n_samples: int = 0
    counts: Optional[np.ndarray] = None   # observed rewards per action in the leaf
    means: Optional[np.ndarray] = None    # their mean, NaN where the count is 0

    @property
    def is_leaf(self) -> bool:
        return self.feature < 0


def _leaf_action(counts: np.ndarray, means: np.ndarray) -> int:
    """Highest observed mean, lowest index on ties; action 0 when nothing is observed."""
    if not (counts > 0).any():
        return 0
    return int(np.argmax(np.where(counts > 0, means, -np.inf)))


@dataclass(eq=False)
class Tree:
    """
    A fitted tree; leaves are numbered 0.. in depth-first order (x = 0 branch first).

    Two trees are equal when their JSON forms are (structure, leaf statistics, fit
    metadata).
    """

    root: _Node
    n_features: int
    n_actions: int
    criterion: str = 'reward'
    lam: float = 0.0
    max_depth: int = 0
    objective: float = math.nan
    value: float = math.nan
    optimal: bool = False
    lower_bound: float = math.nan
    n_samples: int = 0
    _flat: Optional[tuple] = field(default=None, repr=False, compare=False)

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Tree) and self.to_json() == other.to_json()

    __hash__ = None  # mutable

    # ---------------------------------------------------------------- structure
    def _nodes(self) -> list[_Node]:
        out, stack = [], [self.root]
        while stack:
            node = stack.pop()
            out.append(node)
            if not node.is_leaf:
                stack.append(node.if_1)
                stack.append(node.if_0)
        return out

    def _leaf_nodes(self) -> list[_Node]:
        return sorted((nd for nd in self._nodes() if nd.is_leaf), key=lambda nd: nd.leaf_id)

    @property
    def n_leaves(self) -> int:
        return sum(1 for nd in self._nodes() if nd.is_leaf)

    @property
    def depth(self) -> int:
        def rec(nd: _Node) -> int:
            return 0 if nd.is_leaf else 1 + max(rec(nd.if_0), rec(nd.if_1))
        return rec(self.root)

    def _flatten(self) -> tuple:
        if self._flat is None:
            nodes = self._nodes()
            index = {id(nd): i for i, nd in enumerate(nodes)}
            feat = np.array([nd.feature for nd in nodes], dtype=np.int64)
            c0 = np.array(
                [index[id(nd.if_0)] if not nd.is_leaf else i for i, nd in enumerate(nodes)])
            c1 = np.array(
                [index[id(nd.if_1)] if not nd.is_leaf else i for i, nd in enumerate(nodes)])
            leaf = np.array([nd.leaf_id for nd in nodes], dtype=np.int64)
            leaf_nodes = self._leaf_nodes()
            actions = np.array([nd.action for nd in leaf_nodes], dtype=np.int64)
            self._flat = (feat, c0, c1, leaf, self.depth, leaf_nodes, actions)
        return self._flat

    # ---------------------------------------------------------------- inference
    def apply(self, X: Any) -> np.ndarray:
        """Leaf id of every row of X."""
        X = _check_X(X)
        if X.shape[1] != self.n_features:
            raise ValueError(f'X must have {self.n_features} columns, got shape {X.shape}')
        feat, c0, c1, leaf, depth = self._flatten()[:5]
        at = np.zeros(X.shape[0], dtype=np.int64)
        rows = np.arange(X.shape[0])
        for _ in range(depth):
            f = feat[at]
            inner = f >= 0
            bit = X[rows, np.where(inner, f, 0)]
            at = np.where(inner, np.where(bit, c1[at], c0[at]), at)
        return leaf[at]

    def predict(self, X: Any) -> np.ndarray:
        """Return the action chosen for every row of X."""
        return self._flatten()[6][self.apply(X)]

    def leaf_information(self, x: Any) -> tuple[int, np.ndarray, np.ndarray]:
        """
        Return the paper's LeafInformation for one feature row: (leaf id, counts, means).

        counts[a] is the number of observed training rewards for action a in the leaf
        and means[a] their mean (NaN where counts[a] == 0).
        """
        x = np.asarray(x)
        if x.ndim != 1:
            raise ValueError(f'x must be a single feature row (1-D), got shape {x.shape}')
        if x.shape[0] != self.n_features:
            raise ValueError(f'x must have {self.n_features} entries, got shape {x.shape}')
        xb = _check_X(x[None, :], 'x')[0]
        nd = self.root                    # one row: walk the nodes (online decisions)
        while not nd.is_leaf:
            nd = nd.if_1 if xb[nd.feature] else nd.if_0
        return nd.leaf_id, nd.counts.copy(), nd.means.copy()

    def leaves(self) -> Iterator[tuple[int, np.ndarray, np.ndarray, int]]:
        """(leaf_id, counts, means, action) for every leaf, in leaf id order."""
        for nd in self._leaf_nodes():
            yield nd.leaf_id, nd.counts.copy(), nd.means.copy(), nd.action

    def refit_leaves(self, X: Any, R: Any, decide: Any = None) -> 'Tree':
        """
        Return the same structure, leaf statistics, actions and objective recomputed on (X, R).

        Cheap (one pass over the data). The structure is not re-searched, so the result
        is marked not proven optimal and its lower bound is the per-sample bound on
        the new data.

        With ``decide`` (rewards of the same shape, e.g. R with its missing entries
        filled in) the leaf actions, value and objective come from ``decide`` while the
        counts and means stay those of the observed R, which NUSE reads.
        """
        X = _check_X(X)
        R = _check_R(R, X.shape[0])
        if X.shape[1] != self.n_features or R.shape[1] != self.n_actions:
            raise ValueError(f'refit_leaves needs X with {self.n_features} columns and R with '
                             f'{self.n_actions}, got {X.shape} and {R.shape}')
        if decide is not None:
            decide = _check_R(decide, X.shape[0])
            if decide.shape != R.shape:
                raise ValueError(f'decide must have the shape of R {R.shape}, got {decide.shape}')
        tree = _copy_structure(self.root)
        out = Tree(tree, self.n_features, self.n_actions, self.criterion, self.lam, self.max_depth)
        _fill_leaves(out, X, R, decide)
        mode = CRITERIA[self.criterion]
        out.optimal = False
        out.lower_bound = _trivial_lower_bound(R if decide is None else decide, mode, self.lam)
        return out

    # ---------------------------------------------------------------- output
    def to_json(self) -> str:
        def node(nd: _Node) -> dict:
            if nd.is_leaf:
                return {'leaf': nd.leaf_id, 'action': nd.action, 'n_samples': nd.n_samples,
                        'counts': [int(c) for c in nd.counts],
                        'means': [None if math.isnan(v) else float(v) for v in nd.means]}
            return {'feature': nd.feature, 'if_0': node(nd.if_0), 'if_1': node(nd.if_1)}

        def num(v: float) -> Optional[float]:
            return None if math.isnan(v) else float(v)

        return json.dumps({
            'format_version': FORMAT_VERSION, 'n_features': self.n_features,
            'n_actions': self.n_actions, 'criterion': self.criterion, 'lam': self.lam,
            'max_depth': self.max_depth, 'n_samples': self.n_samples,
            'objective': num(self.objective), 'value': num(self.value),
            'optimal': self.optimal, 'lower_bound': num(self.lower_bound), 'tree': node(self.root),
        }, sort_keys=True)

    @classmethod
    def from_json(cls, text: str) -> 'Tree':
        try:
            d = json.loads(text)
        except json.JSONDecodeError as exc:
            raise ValueError(f'tree JSON is not valid JSON: {exc}') from None
        version = d.get('format_version') if isinstance(d, dict) else None
        if version != FORMAT_VERSION:
            raise ValueError(f'format_version must be {FORMAT_VERSION}, got {version!r}')
        try:
            return cls._from_dict(d)
        except (KeyError, TypeError, IndexError) as exc:
            raise ValueError(f'tree JSON is malformed: {exc!r}') from None

    @classmethod
    def _from_dict(cls, d: dict) -> 'Tree':
        n = int(d['n_actions'])

        def node(e: dict) -> _Node:
            if 'leaf' in e:
                counts = np.array(e['counts'], dtype=np.int64)
                means = np.array([math.nan if v is None else v for v in e['means']],
                                 dtype=np.float64)
                if counts.shape != (n,) or means.shape != (n,):
                    raise ValueError(f'leaf {e["leaf"]} must have {n} counts and means')
                return _Node(leaf_id=int(e['leaf']), action=int(e['action']),
                             n_samples=int(e['n_samples']), counts=counts, means=means)
            return _Node(feature=int(e['feature']), if_0=node(e['if_0']), if_1=node(e['if_1']))

        def num(v: Optional[float]) -> float:
            return math.nan if v is None else float(v)

        return cls(node(d['tree']), int(d['n_features']), n, d['criterion'], float(d['lam']),
                   int(d['max_depth']), num(d['objective']), num(d['value']), bool(d['optimal']),
                   num(d['lower_bound']), int(d['n_samples']))

    def save(self, path: Union[str, Path]) -> None:
        Path(path).write_text(self.to_json())

    @classmethod
    def load(cls, path: Union[str, Path]) -> 'Tree':
        return cls.from_json(Path(path).read_text())

    def to_text(self) -> str:
        lines = [
            f'Tree: {self.n_leaves} leaves, depth {self.depth}, objective {self.objective:.6f}, '
            f'value {self.value:.6f}, {"optimal" if self.optimal else "not proven optimal"} '
            f'(lower bound {self.lower_bound:.6f})']

        def rec(nd: _Node, indent: str) -> None:
            if nd.is_leaf:
                stats = ', '.join(f'a{a}: {int(c)}x' + ('' if c == 0 else f' {m:.3f}')
                                  for a, (c, m) in enumerate(zip(nd.counts, nd.means)))
                lines.append(
                    f'{indent}leaf {nd.leaf_id}: action {nd.action} (n={nd.n_samples}; {stats})')
                return
            lines.append(f'{indent}if x[{nd.feature}] == 0:')
            rec(nd.if_0, indent + '  ')
            lines.append(f'{indent}else:  # x[{nd.feature}] == 1')
            rec(nd.if_1, indent + '  ')

        rec(self.root, '')
        return '\n'.join(lines) + '\n'

    def to_dot(self) -> str:
        lines = ['digraph tree {', '  node [fontname="Helvetica"];']
        counter = [0]

        def rec(nd: _Node) -> str:
            name = f'n{counter[0]}'
            counter[0] += 1
            if nd.is_leaf:
                means = ', '.join(
                    '-' if c == 0 else f'{m:.3f}' for c, m in zip(nd.counts, nd.means))
                lines.append(
                    f'  {name} [shape=box, label="leaf {nd.leaf_id}\\naction {nd.action}\\n'
                    f'n={nd.n_samples}\\nmeans [{means}]"];')
                return name
            lines.append(f'  {name} [shape=ellipse, label="x[{nd.feature}]"];')
            a, b = rec(nd.if_0), rec(nd.if_1)
            lines.append(f'  {name} -> {a} [label="0"];')
            lines.append(f'  {name} -> {b} [label="1"];')
            return name

        rec(self.root)
        lines.append('}')
        return '\n'.join(lines) + '\n'


# ------------------------------------------------------------------ construction

def _copy_structure(nd: _Node) -> _Node:
    if nd.is_leaf:
        return _Node()
    return _Node(feature=nd.feature, if_0=_copy_structure(nd.if_0), if_1=_copy_structure(nd.if_1))


def _from_structure(s: Structure) -> _Node:
    if s is None:
        return _Node()
    f, s0, s1 = s
    return _Node(feature=int(f), if_0=_from_structure(s0), if_1=_from_structure(s1))


def _fill_leaves(tree: Tree, X: np.ndarray, R: np.ndarray,
                 decide: Optional[np.ndarray] = None) -> None:
    """
    Assign leaf ids; compute their statistics, actions, the tree's value and objective.

    The statistics (counts, means) are always those of R; the actions, value and
    objective those of ``decide`` when given (see Tree.refit_leaves).
    """
    if decide is not None:
        _fill_leaves(tree, X, decide)
        actions = [nd.action for nd in tree._leaf_nodes()]
        value, objective = tree.value, tree.objective
        _fill_leaves(tree, X, R)
        for nd, a in zip(tree._leaf_nodes(), actions):
            nd.action = a
        tree._flat = None
        tree.value, tree.objective = value, objective
        return
    leaves = []

    def number(nd: _Node) -> None:
        if nd.is_leaf:
            nd.leaf_id = len(leaves)
            leaves.append(nd)
        else:
            number(nd.if_0)
            number(nd.if_1)

    number(tree.root)
    tree._flat = None
    N, n = R.shape
    leaf_of = tree.apply(X)
    observed = ~np.isnan(R)
    sizes = np.bincount(leaf_of, minlength=len(leaves))
    counts = np.zeros((len(leaves), n), dtype=np.int64)
    sums = np.zeros((len(leaves), n))
    np.add.at(counts, leaf_of, observed.astype(np.int64))
    np.add.at(sums, leaf_of, np.where(observed, R, 0.0))
    labels = argmax_labels(R) if tree.criterion == 'misclassification' else None
    value = 0.0
    errors = 0
    for i, nd in enumerate(leaves):
        nd.n_samples = int(sizes[i])
        nd.counts = counts[i].copy()
        with np.errstate(invalid='ignore', divide='ignore'):
            nd.means = np.where(counts[i] > 0, sums[i] / np.maximum(counts[i], 1), np.nan)
        if labels is None:
            nd.action = _leaf_action(nd.counts, nd.means)
        else:
            lab = labels[(leaf_of == i) & (labels >= 0)]
            hist = np.bincount(lab, minlength=n)
            nd.action = int(np.argmax(hist)) if lab.size else 0
            errors += int(lab.size - hist.max()) if lab.size else 0
        if nd.counts[nd.action] > 0:
            value += nd.n_samples * nd.means[nd.action]
    tree._flat = None                     # cached leaf actions are stale now
    tree.n_samples = N
    tree.value = float(value / N) if N else 0.0
    if labels is None:
        tree.objective = float(1.0 - tree.value + tree.lam * len(leaves))
    else:
        n_lab = int((labels >= 0).sum())
        tree.objective = float((errors / n_lab if n_lab else 0.0) + tree.lam * len(leaves))


def _trivial_lower_bound(R: np.ndarray, mode: int, lam: float) -> float:
    """Per-sample bound (see tree_search.per_sample_value_bound) plus one leaf's penalty."""
    N = R.shape[0]
    if mode == MISCLASSIFICATION or N == 0:
        return lam
    return float((1.0 - tree_search.per_sample_value_bound(R, mode)).sum() / N + lam)


# ---------------------------------------------------------------------------- fit

def fit(X: Any, R: Any, lam: float, max_depth: int, time_limit: Optional[float] = None,
        criterion: str = 'reward', engine: str = 'auto') -> Tree:
    """
    Optimal tree for objective 1 - value + lam * leaves (see the module docstring).

    X: (N, m) binary; R: (N, n) rewards in [0, 1], NaN where not observed; lam >= 0 the
    per-leaf penalty; max_depth >= 0 (a single leaf has depth 0); time_limit in
    seconds or None. ``engine``: 'native' (compiled core), 'numpy' (reference) or
    'auto' (native when it builds, else numpy). Returns a proven-optimal tree
    (``optimal``, ``lower_bound == objective``), or on time-out the best tree found
    with a valid lower bound.
    """
    X = _check_X(X)
    R = _check_R(R, X.shape[0])
    if criterion not in CRITERIA:
        raise ValueError(f'criterion must be one of {sorted(CRITERIA)}, got {criterion!r}')
    try:
        lam = float(lam)
    except (TypeError, ValueError):
        raise ValueError(f'lam must be a non-negative number, got {lam!r}') from None
    if not (lam >= 0 and math.isfinite(lam)):
        raise ValueError(f'lam must be a non-negative finite number, got {lam!r}')
    if (isinstance(max_depth, bool) or not isinstance(max_depth, (int, np.integer))
            or max_depth < 0):
        raise ValueError(f'max_depth must be a non-negative integer, got {max_depth!r}')
    max_depth = int(max_depth)
    if engine not in ('auto', 'native', 'numpy'):
        raise ValueError(f"engine must be 'auto', 'native' or 'numpy', got {engine!r}")
    start = time.monotonic()
    deadline = None
    tl: Optional[float] = None
    if time_limit is not None:
        try:
            tl = float(time_limit)
        except (TypeError, ValueError):
            raise ValueError(
                f'time_limit must be a finite number of seconds, got {time_limit!r}') from None
        if not math.isfinite(tl) or tl < 0:
            raise ValueError(
                f'time_limit must be a finite non-negative number of seconds, got {time_limit!r}')
        deadline = start + tl
    N, m = X.shape
    n = R.shape[1]
    if N == 0:
        raise ValueError(f'X must have at least one row, got shape {X.shape}')
    mode = CRITERIA[criterion]
    labels = argmax_labels(R) if mode == MISCLASSIFICATION else None
    W = tree_search.sample_statistics(R, mode, labels)
    # Costs in sample units: the objective times D (N, or the labelled count).
    D = float(N) if mode == REWARD else float((labels >= 0).sum())
    scale = D if D > 0 else 1.0
    pen = lam * scale
    # Per-sample error bound 1 - b_i, the core of every bound used in the search.
    slack = 1.0 - tree_search.per_sample_value_bound(R, mode)
    result = None
    if engine != 'numpy':
        remaining = None if tl is None else max(0.0, deadline - time.monotonic())
        result = tree_search.search_native(X, W, n, mode, pen, max_depth, slack, remaining)
        if result is None:
            from itrs_ros.core.tree import native
            if engine == 'native':
                raise RuntimeError(f'the compiled tree core is unavailable: {native.load_error()}')
            _announce_fallback(native.load_error())
    if result is None:
        result = tree_search.search(X, W, n, mode, pen, max_depth, slack, deadline)
    tree = Tree(_from_structure(result.structure), m, n, criterion, lam, max_depth)
    _fill_leaves(tree, X, R)
    tree.optimal = result.optimal
    if result.optimal:
        tree.lower_bound = tree.objective
    else:
        tree.lower_bound = min(result.lower_bound / scale, tree.objective)
    return tree
