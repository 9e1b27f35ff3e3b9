"""
The paper's synthetic problem (section VII.D) as a :class:`Simulator` backend.

50 binary features, 3 actions, and a hidden partition of feature space (a random
tree of depth ``depth`` over a few of the features). In every part the best action has
mean reward 0.9 (``best_mean``) and the other actions lower means. A state's
features are i.i.d. Bernoulli(``feature_p``) bits; its reward for an action is random
in [0, 1] with the part's mean (Bernoulli, or Beta with that mean).

Determinism, and why every method sees the same stream: the problem (partition and
means) is a function of ``seed``; after ``reset(stream_seed)`` the k-th state of the
episode and the reward of every action on it are functions of (seed, stream_seed, k,
action) alone. The successor of a state does not depend on the action committed, so
ITRS, Naive and the Random Rejector observe the same states and, for an action tried
on the same state, the same reward (the "maximum overlap" of section VII.A). Running
an action twice on a state replays the same trial.

No ROS imports.
"""

from __future__ import annotations

from dataclasses import dataclass
import json
from typing import Sequence

from itrs_ros.core.simulator import Outcome, parse_state_spec
import numpy as np

_ID_BITS = 31
SPEC_FORMAT = 'itrs-synthetic-state/1'
_MAX_STREAM = 1 << _ID_BITS


@dataclass(frozen=True)
class Split:
    """An inner node of the hidden partition (feature == 1 goes to ``one``)."""

    feature: int
    zero: 'Split | int'     # a Split, or the index of a part
    one: 'Split | int'


class SyntheticProblem:
    """Hidden-partition bandit problem; implements :class:`itrs_ros.core.simulator.Simulator`."""

    def __init__(self, seed: int = 0, n_features: int = 50, n_actions: int = 3,
                 depth: int = 2, best_mean: float = 0.9,
                 other_means: tuple[float, float] = (0.2, 0.6), noise: str = 'bernoulli',
                 concentration: float = 10.0, feature_p: float = 0.5,
                 episode_length: int | None = None) -> None:
        if n_features < 1:
            raise ValueError(f'n_features must be >= 1, got {n_features!r}')
        if n_actions < 2:
            raise ValueError(f'n_actions must be >= 2, got {n_actions!r}')
        if not 0 <= depth <= n_features:
            raise ValueError(f'depth must be in [0, n_features], got {depth!r}')
        if not 0.0 <= best_mean <= 1.0:
            raise ValueError(f'best_mean must be in [0, 1], got {best_mean!r}')
        lo, hi = other_means
        if not (0.0 <= lo <= hi < best_mean):
            raise ValueError(
                f'other_means must satisfy 0 <= low <= high < best_mean, got {other_means!r}')
        if noise not in ('bernoulli', 'beta'):
            raise ValueError(f"noise must be 'bernoulli' or 'beta', got {noise!r}")
        if not concentration > 0:
            raise ValueError(f'concentration must be > 0, got {concentration!r}')
        if not 0.0 < feature_p < 1.0:
            raise ValueError(f'feature_p must be in (0, 1), got {feature_p!r}')
        if episode_length is not None and episode_length < 1:
            raise ValueError(f'episode_length must be >= 1 or None, got {episode_length!r}')
        self.seed = int(seed)
        self.n_features = int(n_features)
        self.depth = int(depth)
        self.best_mean = float(best_mean)
        self.noise = noise
        self.concentration = float(concentration)
        self.feature_p = float(feature_p)
        self.episode_length = episode_length
        self._names = tuple(f'action_{i}' for i in range(n_actions))

        rng = np.random.default_rng([self.seed, 0x5EED])
        n_parts = 1 << self.depth
        counter = iter(range(n_parts))

        def build(level: int, used: tuple[int, ...]) -> 'Split | int':
            if level == self.depth:
                return next(counter)
            free = [f for f in range(self.n_features) if f not in used]
            f = int(rng.choice(free))
            return Split(f, build(level + 1, used + (f,)), build(level + 1, used + (f,)))

        self.partition: Split | int = build(0, ())
        # Every action is best somewhere (when there are enough parts), in random order.
        best = np.resize(rng.permutation(n_actions), n_parts)
        rng.shuffle(best)
        means = rng.uniform(lo, hi, size=(n_parts, n_actions))
        means[np.arange(n_parts), best] = self.best_mean
        self.part_means = means                 # (parts, actions) true mean rewards
        self.part_best = best.astype(np.int64)  # (parts,) the best action of each part
        self._stream = 0
        self._k = 0

    # -- the Simulator protocol -------------------------------------------------------

    @property
    def action_names(self) -> Sequence[str]:
        return self._names

    @property
    def n_actions(self) -> int:
        return len(self._names)

    @property
    def state_id(self) -> int:
        return (self._stream << _ID_BITS) | self._k

    @property
    def done(self) -> bool:
        return self.episode_length is not None and self._k >= self.episode_length

    def reset(self, seed: int) -> int:
        """Start the state stream ``seed`` (0 <= seed < 2**31) from its first state."""
        seed = int(seed)
        if not 0 <= seed < _MAX_STREAM:
            raise ValueError(f'seed must be in [0, 2**31), got {seed!r}')
        self._stream, self._k = seed, 0
        return self.state_id

    def observe(self) -> np.ndarray:
        return self.features_of(self.state_id)

    def simulate(self, state_id: int, action: int, commit: bool = False) -> Outcome:
        if int(state_id) != self.state_id:
            raise ValueError(f'state_id {state_id} is not the current state {self.state_id}')
        if not 0 <= int(action) < self.n_actions:
            raise ValueError(f'action must be in [0, {self.n_actions}), got {action!r}')
        if self.done:
            raise ValueError(f'state_id {state_id} is terminal')
        reward = self.reward_of(state_id, int(action))
        next_id = self.state_id
        if commit:
            self._k += 1
            next_id = self.state_id
        return Outcome(state_id=int(state_id), action=int(action), reward=reward,
                       next_state_id=next_id, trailer_empty=bool(commit and self.done),
                       committed=bool(commit))

    def restore(self, state_id: int) -> None:
        """Make ``state_id`` the current state (used by a resumed training loop)."""
        state_id = int(state_id)
        if state_id < 0:
            raise ValueError(f'state_id must be >= 0, got {state_id!r}')
        self._stream, self._k = state_id >> _ID_BITS, state_id & (_MAX_STREAM - 1)

    def state_spec(self, state_id: int | None = None) -> str:
        """JSON from which another process serving the same problem reaches the state."""
        sid = self.state_id if state_id is None else int(state_id)
        return json.dumps({'format': SPEC_FORMAT, 'seed': self.seed, 'n_features': self.n_features,
                           'depth': self.depth, 'state_id': sid})

    def load_state_spec(self, spec: str, make_current: bool = True) -> int:
        """Go to the state ``spec`` names (a state id encodes its stream position)."""
        d = parse_state_spec(spec, SPEC_FORMAT)
        if ((d.get('seed'), d.get('n_features'), d.get('depth'))
                != (self.seed, self.n_features, self.depth)):
            raise ValueError(f'state spec is for another synthetic problem: seed/n_features/depth '
                             f'{(d.get("seed"), d.get("n_features"), d.get("depth"))} vs '
                             f'{(self.seed, self.n_features, self.depth)}')
        sid = int(d['state_id'])
        if make_current:
            self.restore(sid)
        return sid

    # -- ground truth -----------------------------------------------------------------

    def _decode(self, state_id: int) -> tuple[int, int]:
        state_id = int(state_id)
        if state_id < 0:
            raise ValueError(f'state_id must be >= 0, got {state_id!r}')
        return state_id >> _ID_BITS, state_id & (_MAX_STREAM - 1)

    def features_of(self, state_id: int) -> np.ndarray:
        stream, k = self._decode(state_id)
        rng = np.random.default_rng([self.seed, stream, k, 1])
        return (rng.random(self.n_features) < self.feature_p).astype(float)

    def reward_of(self, state_id: int, action: int) -> float:
        stream, k = self._decode(state_id)
        mu = float(self.true_means(self.features_of(state_id))[action])
        rng = np.random.default_rng([self.seed, stream, k, 2, int(action)])
        if self.noise == 'bernoulli':
            return float(rng.random() < mu)
        if mu <= 0.0 or mu >= 1.0:
            return mu
        return float(rng.beta(mu * self.concentration, (1.0 - mu) * self.concentration))

    def part_of(self, X: np.ndarray) -> np.ndarray:
        """Index of the hidden part of every row of X (or of a single row)."""
        X = np.asarray(X)
        single = X.ndim == 1
        X2 = X[None, :] if single else X
        if X2.shape[1] != self.n_features:
            raise ValueError(f'X must have {self.n_features} columns, got shape {X.shape}')
        out = np.empty(X2.shape[0], dtype=np.int64)
        for i, x in enumerate(X2):
            node = self.partition
            while isinstance(node, Split):
                node = node.one if x[node.feature] > 0.5 else node.zero
            out[i] = node
        return out[0] if single else out

    def true_means(self, X: np.ndarray) -> np.ndarray:
        """Return the true mean reward per action: shape (n,) for one row, (N, n) for a matrix."""
        return self.part_means[self.part_of(X)]

    def sample_states(self, count: int, stream_seed: int) -> tuple[np.ndarray, np.ndarray]:
        """Draw a held-out set: features (count, m) of stream ``stream_seed`` and true means."""
        if count < 1:
            raise ValueError(f'count must be >= 1, got {count!r}')
        X = np.stack([self.features_of((int(stream_seed) << _ID_BITS) | k)
                      for k in range(count)])
        return X, self.true_means(X)
