"""
Maps Psi from the perception feature vector x = Phi(v) to m binary features (section VI.A).

- ``encoder.EncoderBinariser``: the paper's EncoderNet, learned from the observed
  rewards (the one module of the core that imports torch);
- :class:`ThermometerBinariser`: a fixed map: per input column, bit k = x > threshold_k,
  thresholds on fixed levels or at training quantiles;
- :class:`IdentityBinariser`: for inputs that are already binary (the synthetic problem);
- :class:`RewardBitsBinariser`: bits read off a ridge reward model per action (beyond
  the paper): predicted reward above its quartiles, and each pair of actions' predicted
  difference above 0 and its quartiles.

All three share ``fit(X, R, seed=...) -> self``, ``encode(X) -> uint8 (N, m)``,
``save(path)`` and ``load(path)``; :func:`make_binariser` and :func:`load_binariser`
pick one by name or by file. No ROS imports.
"""

from __future__ import annotations

import json
import os
from typing import Any, Sequence

from itrs_ros.core.imputation import RidgeRewards
import numpy as np

ENCODER_FORMAT = 'itrs-encoder'
THERMOMETER_FORMAT = 'itrs-thermometer'
IDENTITY_FORMAT = 'itrs-identity'
REWARD_BITS_FORMAT = 'itrs-reward-bits'
FORMAT_VERSION = 1


def _as_matrix(X: Any, name: str = 'X', width: int | None = None) -> np.ndarray:
    X = np.asarray(X, dtype=float)
    if X.ndim == 1:
        X = X[None, :]
    if X.ndim != 2:
        raise ValueError(f'{name} must be a 2-D array (N, d), got shape {X.shape}')
    if width is not None and X.shape[1] != width:
        raise ValueError(f'{name} must have {width} columns, got shape {X.shape}')
    if not np.all(np.isfinite(X)):
        raise ValueError(f'{name} must be finite')
    return X


def _as_rewards(R: Any, N: int) -> np.ndarray:
    R = np.asarray(R, dtype=float)
    if R.ndim != 2 or R.shape[0] != N:
        raise ValueError(f'R must have shape ({N}, n), got {R.shape}')
    obs = ~np.isnan(R)
    if np.any(np.isinf(R)) or np.any((R[obs] < 0) | (R[obs] > 1)):
        raise ValueError('R must hold rewards in [0, 1] or NaN')
    return R


# ----------------------------------------------------------------- fixed binarisers


def _write_json(path: str | os.PathLike, payload: dict) -> None:
    with open(path, 'w', encoding='utf-8') as f:
        json.dump(payload, f, sort_keys=True)


def _read_json(path: str | os.PathLike, fmt: str) -> dict:
    with open(path, encoding='utf-8') as f:
        payload = json.load(f)
    if payload.get('format') != fmt:
        raise ValueError(f'path {os.fspath(path)!r} is not a {fmt} file')
    if payload.get('version') != FORMAT_VERSION:
        raise ValueError(f'path {os.fspath(path)!r}: format version '
                         f'{payload.get("version")!r}, this code reads {FORMAT_VERSION}')
    return payload


class ThermometerBinariser:
    """
    Fixed thermometer code: bit (j, k) = x_j > threshold_{j,k}.

    ``mode='quantile'``: thresholds at the k/(levels+1) quantiles of each training
    column (the fitted map depends on X only, never on R). ``mode='levels'``: fixed
    thresholds ``levels`` (a sequence) or k/(levels+1) for k = 1..levels on [0, 1]
    for every column (e.g. depth values). m = d * levels.
    """

    kind = 'thermometer'

    def __init__(self, levels: int | Sequence[float] = 4, mode: str = 'quantile') -> None:
        if mode not in ('quantile', 'levels'):
            raise ValueError(f"mode must be 'quantile' or 'levels', got {mode!r}")
        if isinstance(levels, (int, np.integer)):
            if levels < 1:
                raise ValueError(f'levels must be >= 1, got {levels!r}')
            self.fractions = [k / (int(levels) + 1) for k in range(1, int(levels) + 1)]
        else:
            if mode == 'quantile':
                raise ValueError('levels must be an integer when mode is quantile')
            self.fractions = [float(v) for v in levels]
            if not self.fractions:
                raise ValueError('levels must not be empty')
        self.mode = mode
        self.thresholds: np.ndarray | None = None     # (d, levels)

    @property
    def m(self) -> int:
        if self.thresholds is None:
            raise RuntimeError('ThermometerBinariser is not fitted: call fit() or load()')
        return int(self.thresholds.size)

    @property
    def fitted(self) -> bool:
        return self.thresholds is not None

    def fit(self, X: Any, R: Any = None, seed: int = 0, **_: Any) -> 'ThermometerBinariser':
        X = _as_matrix(X)
        if self.mode == 'quantile':
            self.thresholds = np.quantile(X, self.fractions, axis=0).T.copy()
        else:
            self.thresholds = np.tile(np.asarray(self.fractions, dtype=float), (X.shape[1], 1))
        return self

    def encode(self, X: Any) -> np.ndarray:
        if self.thresholds is None:
            raise RuntimeError('ThermometerBinariser is not fitted: call fit() or load()')
        X = _as_matrix(X, width=self.thresholds.shape[0])
        bits = X[:, :, None] > self.thresholds[None, :, :]
        return bits.reshape(X.shape[0], -1).astype(np.uint8)

    def save(self, path: str | os.PathLike) -> None:
        if self.thresholds is None:
            raise RuntimeError('ThermometerBinariser is not fitted: call fit() or load()')
        _write_json(path, {'format': THERMOMETER_FORMAT, 'version': FORMAT_VERSION,
                           'mode': self.mode, 'fractions': self.fractions,
                           'thresholds': self.thresholds.tolist()})

    @classmethod
    def load(cls, path: str | os.PathLike) -> 'ThermometerBinariser':
        p = _read_json(path, THERMOMETER_FORMAT)
        out = cls(levels=len(p['fractions']), mode='quantile')
        out.mode = p['mode']
        out.fractions = [float(v) for v in p['fractions']]
        out.thresholds = np.asarray(p['thresholds'], dtype=float)
        return out


class IdentityBinariser:
    """For already-binary inputs: x must be 0/1, the features are x itself."""

    kind = 'identity'

    def __init__(self) -> None:
        self.d: int | None = None

    @property
    def m(self) -> int:
        if self.d is None:
            raise RuntimeError('IdentityBinariser is not fitted: call fit() or load()')
        return self.d

    @property
    def fitted(self) -> bool:
        return self.d is not None

    def fit(self, X: Any, R: Any = None, seed: int = 0, **_: Any) -> 'IdentityBinariser':
        self.d = _as_matrix(X).shape[1]
        return self

    def encode(self, X: Any) -> np.ndarray:
        X = _as_matrix(X, width=self.d)
        if not np.all((X == 0) | (X == 1)):
            raise ValueError('X must be binary (0/1) for the identity binariser')
        return X.astype(np.uint8)

    def save(self, path: str | os.PathLike) -> None:
        _write_json(path, {'format': IDENTITY_FORMAT, 'version': FORMAT_VERSION, 'd': self.m})

    @classmethod
    def load(cls, path: str | os.PathLike) -> 'IdentityBinariser':
        out = cls()
        out.d = int(_read_json(path, IDENTITY_FORMAT)['d'])
        return out


class RewardBitsBinariser:
    """
    Task-relevant bits from a linear reward model (section VI.A allows any map Psi).

    A :class:`~itrs_ros.core.imputation.RidgeRewards` model is fitted on the observed
    rewards. Its columns are the n predicted rewards r_a(x) and, for every pair a < b,
    the predicted difference r_a(x) - r_b(x): n + n(n - 1)/2 linear functions of x.
    Each column is thresholded at the k/(levels + 1) quantiles of the training rows;
    for a difference column the middle threshold is 0 instead, the model's decision
    boundary between a and b. m = levels * (n + n(n - 1)/2). The map has no seed: the
    same data give the same bits, where the EncoderNet's bits move with its seed.

    ``mirror``, a permutation of x's columns, is a symmetry of the rewards that the
    model is fitted with (:class:`~itrs_ros.core.imputation.RidgeRewards`); the bits of a
    fitted map do not depend on it.
    """

    kind = 'reward_bits'

    def __init__(self, lam: float = 3.0, levels: int = 3, coupling: float = 0.0,
                 mirror: Any = None) -> None:
        if int(levels) < 1:
            raise ValueError(f'levels must be >= 1, got {levels!r}')
        self.lam = float(lam)
        self.levels = int(levels)
        self.coupling = float(coupling)
        self.mirror = mirror
        self.model = RidgeRewards(self.lam, self.coupling, mirror=mirror)
        self.pairs: list[tuple[int, int]] = []
        self.thresholds: np.ndarray | None = None     # (columns, levels)

    @property
    def m(self) -> int:
        if self.thresholds is None:
            raise RuntimeError('RewardBitsBinariser is not fitted: call fit() or load()')
        return int(self.thresholds.size)

    @property
    def fitted(self) -> bool:
        return self.thresholds is not None

    def columns(self, X: Any) -> np.ndarray:
        """Return the thresholded linear functions of X: predictions, then differences."""
        if self.thresholds is None:
            raise RuntimeError('RewardBitsBinariser is not fitted: call fit() or load()')
        return self._columns(X)

    def _columns(self, X: Any) -> np.ndarray:
        P = self.model.predict(_as_matrix(X, width=self.model.x_mean.shape[0]))
        return np.c_[P, np.stack([P[:, a] - P[:, b] for a, b in self.pairs], axis=1)
                     if self.pairs else np.zeros((P.shape[0], 0))]

    def fit(self, X: Any, R: Any, seed: int = 0, **_: Any) -> 'RewardBitsBinariser':
        X = _as_matrix(X)
        R = _as_rewards(R, X.shape[0])
        if X.shape[0] == 0:
            raise ValueError('RewardBitsBinariser needs at least one row')
        n = R.shape[1]
        self.model = RidgeRewards(self.lam, self.coupling, mirror=self.mirror).fit(X, R)
        self.pairs = [(a, b) for a in range(n) for b in range(a + 1, n)]
        fractions = [k / (self.levels + 1) for k in range(1, self.levels + 1)]
        self.thresholds = np.quantile(self._columns(X), fractions, axis=0).T.copy()
        self.thresholds[n:, self.levels // 2] = 0.0
        return self

    def encode(self, X: Any) -> np.ndarray:
        cols = self.columns(X)
        bits = cols[:, :, None] > self.thresholds[None, :, :]
        return bits.reshape(cols.shape[0], -1).astype(np.uint8)

    def describe(self, bit: int) -> tuple[str, np.ndarray, float]:
        """Return (text, raw input weights, bias) of bit: 'w . x + b > 0' on raw inputs."""
        n = self.model.weights.shape[1]
        j, k = divmod(int(bit), self.levels)
        W, b = self.model.raw_weights()
        if j < n:
            name, w, c = f'predicted r[a{j}]', W[:, j], b[j]
        else:
            a, a2 = self.pairs[j - n]
            name, w, c = f'predicted r[a{a}] - r[a{a2}]', W[:, a] - W[:, a2], b[a] - b[a2]
        threshold = float(self.thresholds[j, k])
        return f'{name} > {threshold:+.3f}', w, float(c - threshold)

    def save(self, path: str | os.PathLike) -> None:
        if self.thresholds is None:
            raise RuntimeError('RewardBitsBinariser is not fitted: call fit() or load()')
        _write_json(path, {'format': REWARD_BITS_FORMAT, 'version': FORMAT_VERSION,
                           'lam': self.lam, 'levels': self.levels,
                           'coupling': self.coupling, 'pairs': self.pairs,
                           'x_mean': self.model.x_mean.tolist(),
                           'x_scale': self.model.x_scale.tolist(),
                           'weights': self.model.weights.tolist(),
                           'thresholds': self.thresholds.tolist()})

    @classmethod
    def load(cls, path: str | os.PathLike) -> 'RewardBitsBinariser':
        p = _read_json(path, REWARD_BITS_FORMAT)
        out = cls(lam=p['lam'], levels=p['levels'], coupling=p.get('coupling', 0.0))
        out.pairs = [tuple(int(v) for v in ab) for ab in p['pairs']]
        out.model.x_mean = np.asarray(p['x_mean'], dtype=float)
        out.model.x_scale = np.asarray(p['x_scale'], dtype=float)
        out.model.weights = np.asarray(p['weights'], dtype=float)
        out.thresholds = np.asarray(p['thresholds'], dtype=float)
        return out


Binariser = Any   # EncoderBinariser | ThermometerBinariser | IdentityBinariser | RewardBits...


def _encoder_class() -> type:
    from itrs_ros.core.encoder import EncoderBinariser   # torch only when asked for
    return EncoderBinariser


BINARISERS = {'encoder': _encoder_class, 'thermometer': lambda: ThermometerBinariser,
              'identity': lambda: IdentityBinariser,
              'reward_bits': lambda: RewardBitsBinariser}


def make_binariser(kind: str, **options: Any) -> Binariser:
    """Return a new, unfitted binariser by name (a key of BINARISERS)."""
    try:
        cls = BINARISERS[kind]()
    except KeyError:
        raise ValueError(f'binariser must be one of {sorted(BINARISERS)}, got {kind!r}') from None
    return cls(**options)


def load_binariser(path: str | os.PathLike) -> Binariser:
    """Load any binariser saved by one of the classes above."""
    with open(path, 'rb') as f:
        head = f.read(1)
    if head == b'{':
        with open(path, encoding='utf-8') as f:
            fmt = json.load(f).get('format')
        if fmt == THERMOMETER_FORMAT:
            return ThermometerBinariser.load(path)
        if fmt == IDENTITY_FORMAT:
            return IdentityBinariser.load(path)
        if fmt == REWARD_BITS_FORMAT:
            return RewardBitsBinariser.load(path)
        raise ValueError(f'path {os.fspath(path)!r}: unknown binariser format {fmt!r}')
    return _encoder_class().load(path)
