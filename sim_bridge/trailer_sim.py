"""
The PyBullet trailer-unloading :class:`~itrs_ros.core.simulator.Simulator`.

States and their ids
--------------------
A state is the world after the committed action history of one trailer: (seed,
n_boxes, the world's parameters, the history of action *names*). Its id is a 63-bit
hash of exactly that (:func:`state_id_of`), so every process agrees on it, and
``state_spec(id)`` (JSON) lets any process rebuild it with ``load_state_spec``: the
trailer is regenerated from the seed and the history replayed, each action starting
from a world rebuilt from the previous state's recorded poses, which makes the replay
bit-identical (see ``sim_bridge.world``).

Recorded states (box poses and velocities) are kept in a bounded LRU (``cache_states``;
the current state is never evicted), so ``simulate`` on a known state costs one world
rebuild (20-190 ms) plus the action. ``simulate(commit=False)`` never changes the
current state's record; the PyBullet world is rebuilt from it before its next use, so
the world is exactly as before (:meth:`TrailerSimulator.world_digest` reads it back).

Trials and commits: every run of (state, action) is remembered with the state it led
to, and a later ``simulate(s, a)`` of the same pair, trial or commit, reuses it (the
same outcome, ``committed`` as asked, ``wall_seconds`` the time of the call, no new
physics run); a commit then moves on to the run's next state. The ITRS counters count
a pair's first run only and rely on a commit of a tried action costing none; a trial
asked again (a client retrying after a timeout, a trainer restarted before it stored
the answer) costs none either. Since a replay is bit-identical, the reused outcome is
the one a re-run would give.

Observation: ``observe()`` is ``itrs_ros.core.perception.feature_vector`` of the current
state's voxel grid (``voxel_grid()``, sensor model in ``sim_bridge.voxels``). PICK
uses the same grid's heuristic pick point, so EHCPBU describes the executed pick.
"""

from __future__ import annotations

from collections import OrderedDict
from dataclasses import asdict, dataclass, field
import hashlib
import json
import math
import time
from typing import Sequence

from itrs_ros.core import perception
from itrs_ros.core.simulator import Outcome, parse_state_spec
import numpy as np
from sim_bridge.actions import ActionParams, ActionResult, ActionSpec, parse_action, run_action
from sim_bridge.outcome import reward, RewardWeights
from sim_bridge.snapshot import check_record, record_from_json, record_to_json
from sim_bridge.trailer import generate_trailer, N_BOXES_MAX, N_BOXES_MIN, Trailer, TrailerConfig
from sim_bridge.voxels import voxelize
from sim_bridge.world import initial_record, StateRecord, World

SPEC_FORMAT = 'sim_bridge.trailer_state/1'
OUTCOME_FORMAT = 'sim_bridge.trailer_outcome/1'
DEFAULT_ACTIONS = ('pick', 'sweep')


def state_id_of(seed: int, n_boxes: int, world_digest: str, history: Sequence[str]) -> int:
    """63-bit state id of a trailer's committed history (the same in every process)."""
    key = json.dumps([int(seed), int(n_boxes), world_digest, list(history)]).encode()
    return int.from_bytes(hashlib.blake2b(key, digest_size=8).digest(), 'big') & ((1 << 63) - 1)


@dataclass
class _State:
    sid: int
    trailer_key: tuple
    history: tuple[str, ...]
    record: StateRecord
    grid: tuple[np.ndarray, float, np.ndarray] | None = None
    features: perception.PerceptionFeatures | None = None
    trials: dict = field(default_factory=dict)     # action name -> (ActionResult, next sid)


class TrailerSimulator:
    """
    PyBullet trailer unloading behind the ``Simulator`` protocol.

    ``n_boxes`` in [10, 1000]; ``actions`` names as in ``sim_bridge.actions``; the
    voxel edge ``voxel_size`` [m] of the sensor grid; ``cache_states`` bounds the
    recorded-state LRU.
    """

    def __init__(self, n_boxes: int = 300, seed: int = 0,
                 actions: Sequence[str] = DEFAULT_ACTIONS, voxel_size: float = 0.05,
                 config: TrailerConfig | None = None, params: ActionParams | None = None,
                 weights: RewardWeights | None = None, cache_states: int = 64) -> None:
        self.config = config or TrailerConfig()
        self.config.validate()
        self.params = params or ActionParams()
        self.params.validate()
        self.weights = weights or RewardWeights()
        self.weights.validate()
        if isinstance(n_boxes, bool) or not isinstance(n_boxes, (int, np.integer)) or \
                not (N_BOXES_MIN <= n_boxes <= N_BOXES_MAX):
            raise ValueError(f'n_boxes must be an integer in [{N_BOXES_MIN}, {N_BOXES_MAX}], '
                             f'got {n_boxes!r}')
        if not (isinstance(voxel_size, (int, float)) and math.isfinite(voxel_size)
                and 0.01 <= voxel_size <= 0.5):
            raise ValueError(f'voxel_size must be in [0.01, 0.5] m, got {voxel_size!r}')
        if isinstance(cache_states, bool) or not isinstance(cache_states, int) or cache_states < 2:
            raise ValueError(f'cache_states must be an integer >= 2, got {cache_states!r}')
        if isinstance(actions, str) or len(actions) == 0:
            raise ValueError(f'actions must be a non-empty sequence of names, got {actions!r}')
        self._specs: list[ActionSpec] = [parse_action(a, self.config.height) for a in actions]
        names = [s.name for s in self._specs]
        if len(set(names)) != len(names):
            raise ValueError(f'actions must be distinct, got {list(actions)!r}')
        self._names = tuple(names)
        self.n_boxes = int(n_boxes)
        self.voxel_size = float(voxel_size)
        self.cache_states = cache_states
        self._trailers: OrderedDict[tuple, Trailer] = OrderedDict()
        self._states: OrderedDict[int, _State] = OrderedDict()
        self._world: World | None = None
        self._built: int | None = None          # state id the PyBullet world holds
        self._current: int = -1
        # actions run in PyBullet (core.simulator.PhysicsCount): a trial held, or adopted
        # from another simulator, is not run again and not counted again
        self.physics_runs = 0
        self.reset(seed)

    # -- protocol -------------------------------------------------------------------
    @property
    def action_names(self) -> Sequence[str]:
        return self._names

    @property
    def state_id(self) -> int:
        return self._current

    @property
    def done(self) -> bool:
        return self._states[self._current].record.n_boxes == 0

    @property
    def n_boxes_remaining(self) -> int:
        return self._states[self._current].record.n_boxes

    @property
    def seed(self) -> int:
        return self._states[self._current].trailer_key[0]

    def reset(self, seed: int) -> int:
        """Build a settled trailer from ``seed`` (``n_boxes`` boxes); return its root state id."""
        if isinstance(seed, bool) or not isinstance(seed, (int, np.integer)) or seed < 0:
            raise ValueError(f'seed must be a non-negative integer, got {seed!r}')
        self._current = self._root(int(seed), self.n_boxes, self.config).sid
        return self._current

    def observe(self) -> np.ndarray:
        return perception.feature_vector(self.features())

    def simulate(self, state_id: int, action: int, commit: bool = False) -> Outcome:
        t0 = time.perf_counter()
        st = self._known(state_id)
        if isinstance(action, bool) or not isinstance(action, (int, np.integer)) or \
                not (0 <= action < len(self._specs)):
            raise ValueError(f'action must be an index in [0, {len(self._specs)}), got {action!r}')
        spec = self._specs[int(action)]
        reused = spec.name in st.trials and st.trials[spec.name][1] in self._states
        if reused:
            res, nxt = st.trials[spec.name]
            self._touch(nxt)
        else:
            res, nxt = self._run(st, spec)
        nst = self._states[nxt]
        if commit:
            self._current = nxt
        self._evict()
        return Outcome(state_id=int(st.sid), action=int(action),
                       reward=reward(res.unloaded, res.dropped, res.damage, self.weights),
                       boxes_unloaded=res.unloaded, boxes_dropped=res.dropped,
                       damage=float(res.damage), next_state_id=int(nxt),
                       trailer_empty=nst.record.n_boxes == 0, committed=bool(commit),
                       wall_seconds=time.perf_counter() - t0)

    # -- extras ---------------------------------------------------------------------
    def voxel_grid(self, state_id: int | None = None) -> tuple[np.ndarray, float, np.ndarray]:
        """(occupancy uint8 (sx, sy, sz), resolution, origin (3,)) of a state (default current)."""
        st = self._known(self._current if state_id is None else state_id)
        if st.grid is None:
            t = self._trailers[st.trailer_key]
            rec = st.record
            st.grid = voxelize(t.sizes[rec.ids], rec.positions, rec.orientations,
                               t.config.width, t.depth, t.config.height, self.voxel_size)
        return st.grid

    def features(self, state_id: int | None = None) -> perception.PerceptionFeatures:
        st = self._known(self._current if state_id is None else state_id)
        if st.features is None:
            occ, res, org = self.voxel_grid(st.sid)
            st.features = perception.features_from_grid(occ, res, org)
        return st.features

    def trailer(self, state_id: int | None = None) -> Trailer:
        return self._trailers[self._known(self._current if state_id is None
                                          else state_id).trailer_key]

    def record(self, state_id: int | None = None) -> StateRecord:
        """Return the recorded box poses and velocities of a state (default current)."""
        return self._known(self._current if state_id is None else state_id).record

    def state_digest(self, state_id: int | None = None) -> str:
        return self.record(state_id).digest()

    def world_digest(self) -> str:
        """SHA-256 of the PyBullet world's box poses and velocities, read back from it."""
        self._build(self._current)
        return self._world.capture().digest()

    def state_spec(self, state_id: int | None = None) -> str:
        """JSON from which any simulator process rebuilds the state (``load_state_spec``)."""
        st = self._known(self._current if state_id is None else state_id)
        seed, n_boxes, _ = st.trailer_key
        t = self._trailers[st.trailer_key]
        return json.dumps({
            'format': SPEC_FORMAT, 'state_id': st.sid, 'seed': seed, 'n_boxes': n_boxes,
            'actions': list(self._names), 'history': list(st.history),
            'voxel_size': self.voxel_size, 'config': t.config.to_json(),
            'params': asdict(self.params), 'weights': asdict(self.weights),
            # the exact poses and velocities: a simulator that does not know the state
            # rebuilds it from these instead of replaying the history
            'record': record_to_json(st.record)}, sort_keys=True)

    def load_state_spec(self, spec: str, make_current: bool = False) -> int:
        """Rebuild the state described by ``spec`` (replaying its history); its id."""
        d = parse_state_spec(spec, SPEC_FORMAT)
        try:
            config = TrailerConfig.from_json(d['config'])
            if ActionParams(**d['params']) != self.params or \
                    RewardWeights(**d['weights']) != self.weights or \
                    float(d['voxel_size']) != self.voxel_size:
                raise ValueError('state spec was recorded with other action parameters, '
                                 'reward weights or voxel size than this simulator')
            seed, n_boxes, history = int(d['seed']), int(d['n_boxes']), list(d['history'])
        except (KeyError, TypeError) as e:
            raise ValueError(f'state spec is missing or has a bad field: {e}') from None
        target = state_id_of(seed, n_boxes, self._digest(config), history)
        if target in self._states:                 # already recorded here: nothing to replay
            if 'state_id' in d and int(d['state_id']) != target:
                raise ValueError(f'state spec names id {d["state_id"]} but its history '
                                 f'gives {target}')
            if make_current:
                self._current = target
            self._touch(target)
            return target
        if 'state_id' in d and int(d['state_id']) != target:
            raise ValueError(f'state spec names id {d["state_id"]} but its history gives {target}')
        st = self._root(seed, n_boxes, config)
        if 'record' in d:                          # a snapshot: no physics to replay
            rec = record_from_json(d['record'])
            check_record(rec, self._trailers[st.trailer_key])
            self._states[target] = _State(sid=target, trailer_key=st.trailer_key,
                                          history=tuple(history),
                                          record=rec)
            self._touch(target)
            if make_current:
                self._current = target
            self._evict()
            return target
        for name in history:
            spec_a = parse_action(name, config.height)
            if name in st.trials and st.trials[name][1] in self._states:
                st = self._states[st.trials[name][1]]
            else:
                st = self._states[self._run(st, spec_a)[1]]
        if 'state_id' in d and int(d['state_id']) != st.sid:
            raise ValueError(f'state spec names id {d["state_id"]} but its history gives {st.sid}')
        if make_current:
            self._current = st.sid
        self._evict()
        return st.sid

    def outcome_spec(self, state_id: int, action: int) -> str:
        """
        Return the JSON of a trial already run here.

        It holds the result and the state it led to (with its snapshot), so another
        simulator can commit that action without running it.
        """
        st = self._known(state_id)
        name = self._specs[int(action)].name
        if name not in st.trials or st.trials[name][1] not in self._states:
            raise ValueError(f'action {name!r} was not run on state {state_id} here')
        res, nxt = st.trials[name]
        return json.dumps({'format': OUTCOME_FORMAT, 'state_id': st.sid, 'action': name,
                           'result': asdict(res), 'next': json.loads(self.state_spec(nxt))},
                          sort_keys=True)

    def adopt_outcome(self, spec: str) -> int:
        """
        Take over a trial another simulator ran (``outcome_spec``).

        A later commit of that action on that state reuses it. The state must be known
        here.
        """
        d = parse_state_spec(spec, OUTCOME_FORMAT)
        try:
            st = self._known(int(d['state_id']))
            name = str(d['action'])
            result = ActionResult(**{**d['result'], 'pick_point': tuple(d['result']['pick_point'])
                                     if d['result'].get('pick_point') is not None else None})
            nxt = self.load_state_spec(json.dumps(d['next']))
        except (KeyError, TypeError) as e:
            raise ValueError(f'outcome spec is missing or has a bad field: {e}') from None
        if name not in self._names:
            raise ValueError(
                f'outcome spec action {name!r} is not in this action set {self._names}')
        expected = state_id_of(*st.trailer_key, st.history + (name,))
        if nxt != expected:
            raise ValueError(
                f'outcome spec leads to state {nxt}, but {name!r} on {st.sid} leads to {expected}')
        result.check(st.record.n_boxes, self._states[nxt].record.n_boxes)
        st.trials[name] = (result, nxt)
        return nxt

    def close(self) -> None:
        if self._world is not None:
            self._world.close()
            self._world = None

    # -- internals ------------------------------------------------------------------
    def _digest(self, config: TrailerConfig) -> str:
        h = hashlib.sha256(json.dumps([config.to_json(), asdict(self.params),
                                       asdict(self.weights), self.voxel_size],
                                      sort_keys=True).encode())
        return h.hexdigest()[:16]

    def _known(self, state_id) -> _State:
        if isinstance(state_id, bool) or not isinstance(state_id, (int, np.integer)):
            raise ValueError(f'state_id must be an integer, got {state_id!r}')
        st = self._states.get(int(state_id))
        if st is None:
            raise ValueError(f'unknown state id {state_id}: not recorded here (load it with '
                             'load_state_spec)')
        self._states.move_to_end(st.sid)
        return st

    def _touch(self, sid: int) -> None:
        self._states.move_to_end(sid)

    def _evict(self) -> None:
        while len(self._states) > self.cache_states:
            for sid in self._states:
                if sid != self._current:
                    del self._states[sid]
                    break
        live = {s.trailer_key for s in self._states.values()}
        for key in [k for k in self._trailers if k not in live]:
            del self._trailers[key]

    def _world_for(self, trailer: Trailer) -> World:
        if self._world is None:
            self._world = World(trailer)
        elif self._world.trailer is not trailer:
            self._world.set_trailer(trailer)
        return self._world

    def _build(self, sid: int) -> None:
        st = self._states[sid]
        w = self._world_for(self._trailers[st.trailer_key])
        w.build(st.record)
        self._built = sid

    def _root(self, seed: int, n_boxes: int, config: TrailerConfig) -> _State:
        key = (seed, n_boxes, self._digest(config))
        sid = state_id_of(seed, n_boxes, key[2], [])
        if sid in self._states:
            self._touch(sid)
            return self._states[sid]
        trailer = self._trailers.get(key) or generate_trailer(seed, n_boxes, config)
        self._trailers[key] = trailer
        w = self._world_for(trailer)
        w.build(initial_record(trailer))
        w.settle(config.settle_max_seconds)
        st = _State(sid=sid, trailer_key=key, history=(), record=w.capture())
        self._built = None                     # the world holds the settled, not rebuilt, pile
        self._states[sid] = st
        return st

    def _run(self, st: _State, spec: ActionSpec) -> tuple[ActionResult, int]:
        pick = None
        if spec.kind == 'pick':
            occ, res, org = self.voxel_grid(st.sid)
            pick = perception.pick_location(occ, res, org, spec.target_z,
                                            plunger_width=self.params.plunger_width,
                                            plunger_height=self.params.plunger_height)
        self._build(st.sid)
        w = self._world
        result = run_action(w, spec, pick, self.params, self.weights)
        rec = w.capture()
        self._built = None                     # the world moved off every recorded state
        self.physics_runs += 1
        history = st.history + (spec.name,)
        seed, n_boxes, digest = st.trailer_key
        nxt = state_id_of(seed, n_boxes, digest, history)
        if nxt not in self._states:
            self._states[nxt] = _State(sid=nxt, trailer_key=st.trailer_key, history=history,
                                       record=rec)
        st.trials[spec.name] = (result, nxt)
        self._touch(nxt)
        return result, nxt
