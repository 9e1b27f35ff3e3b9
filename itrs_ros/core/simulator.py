"""
The simulator contract shared by the ITRS loop, the simulator backends and the nodes.

Any backend (the PyBullet trailer in ``sim_bridge``, a replay of a recorded oracle
table, the paper's synthetic problem) implements :class:`Simulator`; the ITRS loop,
its baselines and the simulator node see nothing else. No ROS imports here.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
import json
from typing import Iterator, Protocol, runtime_checkable, Sequence

import numpy as np


@dataclass(frozen=True)
class Outcome:
    """What one simulator run of ``action`` on state ``state_id`` produced."""

    state_id: int
    action: int
    reward: float               # in [0, 1], the paper's R(s, a)
    boxes_unloaded: int = 0
    boxes_dropped: int = 0
    damage: float = 0.0
    next_state_id: int = -1     # the state the action led to
    trailer_empty: bool = False
    committed: bool = False     # True when the world moved on to next_state_id
    wall_seconds: float = 0.0

    def to_dict(self) -> dict:
        return asdict(self)


@runtime_checkable
class Simulator(Protocol):
    """
    A resettable simulator whose every candidate action can be tried on one state.

    The paper's second assumption (section II): the simulator can be reset to a state
    so that each action's outcome on it can be recorded.
    """

    @property
    def action_names(self) -> Sequence[str]:
        """Names of the n actions; an action is its index in this sequence."""

    @property
    def state_id(self) -> int:
        """Id of the current state."""

    @property
    def done(self) -> bool:
        """Return True when the current state is terminal (the trailer is empty)."""

    def reset(self, seed: int) -> int:
        """Start a new episode from ``seed``; return the new current state id."""

    def observe(self) -> np.ndarray:
        """Feature vector x = Phi(v) of the current state (1-D float array)."""

    def simulate(self, state_id: int, action: int, commit: bool = False) -> Outcome:
        """
        Run ``action`` on ``state_id``.

        ``commit=False`` leaves the simulator exactly in ``state_id``; ``commit=True``
        moves the current state on to the outcome. Unknown states or actions raise
        ``ValueError``.
        """


# Optional abilities. A backend declares one by implementing its methods; callers test
# with ``isinstance(sim, Ability)`` and fall back when it is missing.


@runtime_checkable
class Restorable(Protocol):
    """Can make a stored state current again (a resumed trainer needs it)."""

    def restore(self, state_id: int) -> None:
        """Make ``state_id`` the current state, or raise ValueError."""


@runtime_checkable
class BatchSimulator(Protocol):
    """Runs several trials of one state at once (a pool of simulators)."""

    def simulate_many(self, state_id: int, actions: Sequence[int]) -> Iterator[Outcome]:
        """commit=False runs of ``actions`` on ``state_id``, yielded as they finish."""


@runtime_checkable
class StateSpecs(Protocol):
    """States travel as self-contained specs (``Simulate.state_spec``)."""

    def state_spec(self, state_id: int | None = None) -> str:
        """Return the spec of ``state_id`` (default: the current state)."""

    def load_state_spec(self, spec: str, make_current: bool = False) -> int:
        """Rebuild the state a spec describes; return its id."""


@runtime_checkable
class OutcomeAdoption(Protocol):
    """A commit can adopt an outcome another simulator already ran."""

    def outcome_spec(self, state_id: int, action: int) -> str:
        """Return the spec of the outcome of a run of ``action`` on ``state_id``."""

    def adopt_outcome(self, spec: str) -> int:
        """Move the current state on to an adopted outcome; return its id."""


@runtime_checkable
class PhysicsCount(Protocol):
    """
    Counts the actions it really ran, apart from any count the trainer keeps.

    ``physics_runs``: actions run in the physics engine since the backend was built. A
    trial it still holds, asked again or committed, is not run again and not counted
    again, and neither is an outcome adopted from another simulator.
    """

    physics_runs: int


@runtime_checkable
class VoxelSource(Protocol):
    """Has a voxel occupancy grid of its state (the perception pipeline's input)."""

    def voxel_grid(self, state_id: int | None = None) -> tuple[np.ndarray, float, np.ndarray]:
        """(occupancy uint8 (x, y, z), resolution, origin) of ``state_id``."""


@runtime_checkable
class BoxPoses(Protocol):
    """Knows its boxes (the viewers draw them): sizes (``trailer().sizes``) and current poses."""

    def record(self, state_id: int | None = None):
        """Return the state's box ids, positions and orientations (x, y, z, w)."""

    def trailer(self, state_id: int | None = None):
        """Return the state's boxes as generated: ``sizes`` holds (n, 3) extents by box id."""


def parse_state_spec(spec: str, fmt: str) -> dict:
    """
    Parse a state spec (``Simulate.state_spec``) in format ``fmt`` into its JSON object.

    Raises ValueError saying what is wrong.
    """
    try:
        d = json.loads(spec)
    except (TypeError, json.JSONDecodeError) as e:
        raise ValueError(f'state spec is not JSON: {e}') from None
    if not isinstance(d, dict) or d.get('format') != fmt:
        got = d.get('format') if isinstance(d, dict) else d
        raise ValueError(f'state spec format must be {fmt!r}, got {got!r}')
    return d
