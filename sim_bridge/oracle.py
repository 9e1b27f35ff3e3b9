"""
Recording oracle episodes: every action's outcome at every state of an unload episode.

An episode starts from ``sim.reset(seed)``; at each state all actions are tried
(``commit=False``), then one is committed to move on (the commit reuses its trial, so
it costs no extra run) until the trailer is empty, ``max_steps`` states were
recorded, or ``stall_limit`` (20) committed actions in a row unloaded nothing (a pile
no action can move; the episode would only repeat it). The committed action is chosen by ``rule``:

* ``'best'``: the highest reward (ties: the lowest index);
* ``'random'``: uniform;
* ``'mixed'`` (default): random with probability ``epsilon`` (0.3), else best, so the
  states cover both good and poor unloading histories.

The random draws come from ``numpy.random.default_rng([seed, step])``: a resumed or
re-run episode makes the same choices.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Iterator, Mapping, Sequence

from itrs_ros.core.simulator import Outcome
import numpy as np
from sim_bridge.replay import OracleTable

RULES = ('best', 'random', 'mixed')


@dataclass
class OracleRow:
    """One recorded state: features, the trial of every action, the committed action."""

    state_id: int
    features: np.ndarray
    outcomes: list[Outcome] = field(default_factory=list)   # empty on a terminal state
    committed_action: int = -1                              # -1: terminal
    next_state_id: int = -1
    skipped: bool = False       # already recorded (resume): only the commit was replayed


def choose(rule: str, rewards: Sequence[float], seed: int, step: int, epsilon: float = 0.3) -> int:
    if rule not in RULES:
        raise ValueError(f'rule must be one of {RULES}, got {rule!r}')
    if not (0.0 <= epsilon <= 1.0):
        raise ValueError(f'epsilon must be in [0, 1], got {epsilon!r}')
    rng = np.random.default_rng([int(seed), int(step)])
    u, pick = rng.random(), int(rng.integers(len(rewards)))
    if rule == 'random' or (rule == 'mixed' and u < epsilon):
        return pick
    r = np.asarray(rewards, dtype=float)
    return int(np.flatnonzero(r == r.max())[0])


def run_episode(sim, seed: int, max_steps: int = 1000, rule: str = 'mixed',
                epsilon: float = 0.3, skip: Mapping[int, int] | None = None,
                stall_limit: int = 20) -> Iterator[OracleRow]:
    """
    Yield the rows of the episode of trailer ``seed`` (the last one terminal).

    ``skip`` maps state ids already recorded to their committed action: those states
    are only committed (one run, no trials) and yielded with ``skipped=True``.
    """
    if max_steps < 1:
        raise ValueError(f'max_steps must be >= 1, got {max_steps!r}')
    if stall_limit < 1:
        raise ValueError(f'stall_limit must be >= 1, got {stall_limit!r}')
    sim.reset(seed)
    n = len(sim.action_names)
    step = stalled = 0
    while True:
        sid = int(sim.state_id)
        if sim.done or step >= max_steps or stalled >= stall_limit:
            yield OracleRow(state_id=sid, features=np.asarray(sim.observe(), np.float32))
            return
        if skip and sid in skip:
            o = sim.simulate(sid, int(skip[sid]), commit=True)
            stalled = 0 if o.boxes_unloaded else stalled + 1
            yield OracleRow(state_id=sid, features=np.zeros(0, np.float32),
                            committed_action=int(skip[sid]), next_state_id=o.next_state_id,
                            skipped=True)
        else:
            x = np.asarray(sim.observe(), np.float32)
            outs = [sim.simulate(sid, a) for a in range(n)]
            a = choose(rule, [o.reward for o in outs], seed, step, epsilon)
            done = sim.simulate(sid, a, commit=True)
            stalled = 0 if done.boxes_unloaded else stalled + 1
            yield OracleRow(state_id=sid, features=x, outcomes=outs, committed_action=a,
                            next_state_id=done.next_state_id)
        step += 1


def table_from_episodes(action_names: Sequence[str],
                        episodes: Sequence[tuple[int, Sequence[OracleRow]]]) -> OracleTable:
    """Build an :class:`OracleTable` from recorded (seed, rows) episodes (no skipped rows)."""
    n = len(action_names)
    sids, feats, ep, sd, ca = [], [], [], [], []
    cols = {k: [] for k in ('reward', 'boxes_unloaded', 'boxes_dropped', 'damage',
                            'next_state_id', 'trailer_empty')}
    for e, (seed, rows) in enumerate(episodes):
        for r in rows:
            if r.skipped:
                raise ValueError(f'row of state {r.state_id} was skipped: no trials to tabulate')
            sids.append(r.state_id)
            feats.append(r.features)
            ep.append(e)
            sd.append(seed)
            ca.append(r.committed_action)
            by_a = {o.action: o for o in r.outcomes}
            cols['reward'].append([by_a[a].reward if a in by_a else np.nan for a in range(n)])
            for k in ('boxes_unloaded', 'boxes_dropped', 'damage', 'next_state_id',
                      'trailer_empty'):
                cols[k].append([getattr(by_a[a], k) if a in by_a else
                                (-1 if k == 'next_state_id' else 0) for a in range(n)])
    return OracleTable(action_names=tuple(action_names), state_ids=np.array(sids),
                       features=np.stack(feats), episode=np.array(ep), seed=np.array(sd),
                       committed_action=np.array(ca),
                       **{k: np.array(v) for k, v in cols.items()})
