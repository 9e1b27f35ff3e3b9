"""
A replay :class:`~itrs_ros.core.simulator.Simulator` over a recorded oracle table.

The oracle table (``bench/make_standard_dataset.py`` records one) holds, for every
state of some unload episodes in episode order, its feature vector and the recorded
outcome of every action. Replaying it costs microseconds per run, so it is the
backend for experiments and for tests of the ROS graph.

Semantics
---------
* ``reset(seed)``: the episode recorded from trailer ``seed`` if there is one, else
  episode ``seed % n_episodes``; the current state is the episode's first state.
* ``simulate(s, a)`` on any state of the table returns the recorded outcome of ``a``
  on ``s`` (the same every time: a replay is a lookup). ``commit=True`` moves to the
  next recorded state of the episode *whatever the action*, because only one
  continuation was recorded; the returned ``next_state_id`` is that state, so it
  always matches ``state_id`` afterwards. The recorded episode's last state is
  terminal (``done``): the trailer was empty, or the recording stopped there.
* An unknown state, an action out of range, or an action not recorded on that state
  raises ``ValueError``.

In a store (``itrs_ros.core.store``), an oracle table is: one ``states`` row per state
(features, ``episode``, trailer ``seed``), ``kind='oracle'`` outcome rows, one per
(state, action), where the row of the action the episode went on with has
``committed=True`` (its ``next_state_id`` links the episode), a features-only row for
each episode's terminal state, and meta ``action_names`` / ``n_actions`` and
``oracle_episodes`` (``{first state id: trailer seed}``).
"""

from __future__ import annotations

from dataclasses import dataclass
import json
import math
import time
from typing import Sequence

from itrs_ros.core.simulator import Outcome, parse_state_spec
import numpy as np

SPEC_FORMAT = 'sim_bridge.replay_state/1'


@dataclass
class OracleTable:
    """
    Every action's outcome at every recorded state; rows in episode order.

    Per-state arrays have N rows, per-(state, action) arrays are (N, n). Rows of an
    episode are contiguous; the last row of each episode is terminal, and its action
    entries are unused (reward nan).
    """

    action_names: tuple[str, ...]
    state_ids: np.ndarray        # (N,) int64
    features: np.ndarray         # (N, d) float32
    episode: np.ndarray          # (N,) int64 episode index, non-decreasing
    seed: np.ndarray             # (N,) int64 trailer seed of the episode (-1 unknown)
    committed_action: np.ndarray  # (N,) int64 action the episode went on with, -1 terminal
    reward: np.ndarray           # (N, n) float64, nan where not recorded
    boxes_unloaded: np.ndarray   # (N, n) int64
    boxes_dropped: np.ndarray    # (N, n) int64
    damage: np.ndarray           # (N, n) float64
    next_state_id: np.ndarray    # (N, n) int64 recorded successor of each action
    trailer_empty: np.ndarray    # (N, n) bool

    def __post_init__(self) -> None:
        self.action_names = tuple(str(a) for a in self.action_names)
        self.state_ids = np.asarray(self.state_ids, dtype=np.int64).reshape(-1)
        n_states, n = self.state_ids.size, len(self.action_names)
        self.features = np.asarray(self.features, dtype=np.float32)
        self.episode = np.asarray(self.episode, dtype=np.int64).reshape(-1)
        self.seed = np.asarray(self.seed, dtype=np.int64).reshape(-1)
        self.committed_action = np.asarray(self.committed_action, dtype=np.int64).reshape(-1)
        self.reward = np.asarray(self.reward, dtype=np.float64)
        self.boxes_unloaded = np.asarray(self.boxes_unloaded, dtype=np.int64)
        self.boxes_dropped = np.asarray(self.boxes_dropped, dtype=np.int64)
        self.damage = np.asarray(self.damage, dtype=np.float64)
        self.next_state_id = np.asarray(self.next_state_id, dtype=np.int64)
        self.trailer_empty = np.asarray(self.trailer_empty, dtype=bool)
        if n == 0 or len(set(self.action_names)) != n:
            raise ValueError(f'action_names must be distinct and non-empty, '
                             f'got {self.action_names!r}')
        if n_states == 0:
            raise ValueError('an oracle table needs at least one state')
        if self.features.ndim != 2 or self.features.shape[0] != n_states:
            raise ValueError(f'features must be ({n_states}, d), got {self.features.shape}')
        if not np.all(np.isfinite(self.features)):
            raise ValueError('features must be finite')
        for name in ('episode', 'seed', 'committed_action'):
            if getattr(self, name).shape != (n_states,):
                raise ValueError(f'{name} must have {n_states} entries, got '
                                 f'{getattr(self, name).shape}')
        for name in ('reward', 'boxes_unloaded', 'boxes_dropped', 'damage', 'next_state_id',
                     'trailer_empty'):
            if getattr(self, name).shape != (n_states, n):
                raise ValueError(f'{name} must be ({n_states}, {n}), '
                                 f'got {getattr(self, name).shape}')
        if len(np.unique(self.state_ids)) != n_states:
            raise ValueError('state_ids must be distinct')
        if np.any(np.diff(self.episode) < 0):
            raise ValueError('rows must be in episode order (episode non-decreasing)')
        r = self.reward[~np.isnan(self.reward)]
        if np.any((r < 0) | (r > 1)):
            raise ValueError(f'rewards must be in [0, 1], found {r[(r < 0) | (r > 1)][0]!r}')
        last = self.is_last()
        ca = self.committed_action
        if np.any(ca[last] != -1) or np.any((ca[~last] < 0) | (ca[~last] >= n)):
            raise ValueError('committed_action must be -1 on the last state of each episode '
                             f'and an action in [0, {n}) elsewhere')
        rows = np.nonzero(~last)[0]
        if np.any(np.isnan(self.reward[rows, ca[rows]])):
            raise ValueError('the committed action of every non-terminal state must be recorded')

    @property
    def n_states(self) -> int:
        return int(self.state_ids.size)

    @property
    def n_actions(self) -> int:
        return len(self.action_names)

    def is_last(self) -> np.ndarray:
        """(N,) True on the last (terminal) row of each episode."""
        return np.append(np.diff(self.episode) != 0, True)

    def episodes(self) -> list[np.ndarray]:
        """Row indices of each episode, in order."""
        starts = np.flatnonzero(np.append(True, np.diff(self.episode) != 0))
        return np.split(np.arange(self.n_states), starts[1:])

    # -- store ----------------------------------------------------------------------
    def to_store(self, store, kind: str = 'oracle') -> None:
        """Write the table into an ``itrs_ros.core.store.Store`` (layout: module docstring)."""
        store.update_meta({'action_names': list(self.action_names), 'n_actions': self.n_actions})
        eps = {}
        for rows in self.episodes():
            first = int(rows[0])
            eps[str(int(self.state_ids[first]))] = int(self.seed[first])
            for i in rows.tolist():
                store.add_state(int(self.state_ids[i]), self.features[i],
                                episode=int(self.episode[i]), seed=int(self.seed[i]))
            for i in rows[:-1].tolist():
                for a in range(self.n_actions):
                    if math.isnan(self.reward[i, a]):
                        continue
                    com = a == self.committed_action[i]
                    store.add_outcome(self.outcome(i, a, committed=com,
                                                   next_id=int(self.state_ids[i + 1]) if com
                                                   else None), kind)
        old = store.get_meta('oracle_episodes', {}) or {}
        old.update(eps)
        store.set_meta('oracle_episodes', old)

    @classmethod
    def from_store(cls, store, kind: str = 'oracle',
                   action_names: Sequence[str] | None = None) -> 'OracleTable':
        """
        Read an oracle table written by :meth:`to_store` or ``make_standard_dataset``.

        States with outcomes are grouped per state; episodes are followed along the
        committed outcomes from the states nothing leads to. A state whose outcomes
        are not all recorded ends its episode early (the row is kept as terminal).
        """
        names = list(action_names) if action_names is not None else store.get_meta('action_names')
        rows = store.outcomes(kind=kind)
        if not rows:
            raise ValueError(f'store {getattr(store, "path", store)!r} holds no {kind!r} outcomes')
        n_meta = store.get_meta('n_actions')
        n = len(names) if names else int(n_meta or (max(r.outcome.action for r in rows) + 1))
        names = tuple(names) if names else tuple(f'a{i}' for i in range(n))
        order: list[int] = []
        per: dict[int, dict[int, Outcome]] = {}
        nxt: dict[int, int] = {}
        for r in rows:
            o = r.outcome
            if o.action >= n:
                raise ValueError(f'store holds action {o.action} but the action set is {names}')
            if o.state_id not in per:
                per[o.state_id] = {}
                order.append(o.state_id)
            per[o.state_id].setdefault(o.action, o)      # the first run of each action
            if o.committed and o.state_id not in nxt:
                nxt[o.state_id] = o.next_state_id
        seeds = {int(k): int(v) for k, v in (store.get_meta('oracle_episodes', {}) or {}).items()}
        targets = set(nxt.values())
        roots = [s for s in order if s not in targets]
        sids, ep, sd, ca = [], [], [], []
        seen: set[int] = set()
        for e, root in enumerate(roots):
            s = root
            while True:
                if s in seen:
                    raise ValueError(f'state {s} is reached twice: the committed outcomes '
                                     'do not form episodes')
                seen.add(s)
                complete = s in per and len(per[s]) == n and s in nxt
                if s not in per and not store.has_state(s):
                    if ca:                  # the recording stopped before this state:
                        ca[-1] = -1         # its predecessor ends the episode
                    break
                sids.append(s)
                ep.append(e)
                sd.append(seeds.get(root, -1))
                if not complete:
                    ca.append(-1)
                    break
                com = [a for a, o in per[s].items() if o.committed]
                ca.append(com[0])
                s = nxt[s]
        N = len(sids)
        reward = np.full((N, n), np.nan)
        unl = np.zeros((N, n), np.int64)
        drp = np.zeros((N, n), np.int64)
        dmg = np.zeros((N, n))
        nid = np.full((N, n), -1, np.int64)
        emp = np.zeros((N, n), bool)
        for i, s in enumerate(sids):
            for a, o in per.get(s, {}).items():
                reward[i, a], unl[i, a], drp[i, a] = o.reward, o.boxes_unloaded, o.boxes_dropped
                dmg[i, a], nid[i, a], emp[i, a] = o.damage, o.next_state_id, o.trailer_empty
        feats = np.stack([store.features(s) for s in sids]).astype(np.float32)
        return cls(action_names=names, state_ids=np.array(sids), features=feats,
                   episode=np.array(ep), seed=np.array(sd), committed_action=np.array(ca),
                   reward=reward, boxes_unloaded=unl, boxes_dropped=drp, damage=dmg,
                   next_state_id=nid, trailer_empty=emp)

    def outcome(self, row: int, action: int, committed: bool = False,
                next_id: int | None = None, wall_seconds: float = 0.0) -> Outcome:
        return Outcome(state_id=int(self.state_ids[row]), action=int(action),
                       reward=float(self.reward[row, action]),
                       boxes_unloaded=int(self.boxes_unloaded[row, action]),
                       boxes_dropped=int(self.boxes_dropped[row, action]),
                       damage=float(self.damage[row, action]),
                       next_state_id=int(self.next_state_id[row, action] if next_id is None
                                         else next_id),
                       trailer_empty=bool(self.trailer_empty[row, action]),
                       committed=bool(committed), wall_seconds=wall_seconds)


class ReplaySimulator:
    """The ``Simulator`` protocol over an :class:`OracleTable` (semantics above)."""

    def __init__(self, table: OracleTable, seed: int = 0) -> None:
        if not isinstance(table, OracleTable):
            raise ValueError(f'table must be an OracleTable, got {type(table).__name__}')
        self.table = table
        self._row = {int(s): i for i, s in enumerate(table.state_ids.tolist())}
        self._last = table.is_last()
        self._starts = [int(r[0]) for r in table.episodes()]
        self._by_seed: dict[int, int] = {}
        for e, r0 in enumerate(self._starts):
            self._by_seed.setdefault(int(table.seed[r0]), e)
        self._current = 0
        self.runs = 0
        self.reset(seed)

    @property
    def action_names(self) -> Sequence[str]:
        return self.table.action_names

    @property
    def state_id(self) -> int:
        return int(self.table.state_ids[self._current])

    @property
    def done(self) -> bool:
        return bool(self._last[self._current])

    @property
    def n_episodes(self) -> int:
        return len(self._starts)

    def reset(self, seed: int) -> int:
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f'seed must be a non-negative integer, got {seed!r}')
        e = self._by_seed.get(int(seed), int(seed) % self.n_episodes)
        self._current = self._starts[e]
        return self.state_id

    def observe(self) -> np.ndarray:
        return self.table.features[self._current].copy()

    def features_of(self, state_id: int) -> np.ndarray:
        return self.table.features[self._row_of(state_id)].copy()

    def simulate(self, state_id: int, action: int, commit: bool = False) -> Outcome:
        t0 = time.perf_counter()
        row = self._row_of(state_id)
        n = self.table.n_actions
        if isinstance(action, bool) or not isinstance(action, (int, np.integer)) or \
                not (0 <= action < n):
            raise ValueError(f'action must be an index in [0, {n}), got {action!r}')
        if math.isnan(self.table.reward[row, action]):
            why = 'a terminal state' if self._last[row] else 'this state'
            raise ValueError(f'action {action} ({self.table.action_names[action]!r}) was not '
                             f'recorded on state {state_id} ({why})')
        self.runs += 1
        next_id = None
        if commit:
            if self._last[row]:
                raise ValueError(f'state {state_id} ends its recorded episode: cannot commit')
            next_id = int(self.table.state_ids[row + 1])
            self._current = row + 1
        return self.table.outcome(row, int(action), committed=commit, next_id=next_id,
                                  wall_seconds=time.perf_counter() - t0)

    def state_spec(self, state_id: int | None = None) -> str:
        sid = self.state_id if state_id is None else int(state_id)
        self._row_of(sid)
        return json.dumps({'format': SPEC_FORMAT, 'state_id': sid})

    def load_state_spec(self, spec: str, make_current: bool = False) -> int:
        d = parse_state_spec(spec, SPEC_FORMAT)
        row = self._row_of(d.get('state_id'))
        if make_current:
            self._current = row
        return int(self.table.state_ids[row])

    def _row_of(self, state_id) -> int:
        if isinstance(state_id, bool) or not isinstance(state_id, (int, np.integer)):
            raise ValueError(f'state_id must be an integer, got {state_id!r}')
        row = self._row.get(int(state_id))
        if row is None:
            raise ValueError(f'unknown state id {state_id}: not in the oracle table')
        return row
