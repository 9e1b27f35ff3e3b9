"""
What a simulator node says of itself on ``/diagnostics``.

A physics run can take seconds to minutes. The simulator publishes its status as a
request starts and as it ends, besides once a second, so a monitor (Foxglove's
Diagnostics panel, rqt_runtime_monitor) shows which action is being tried or
committed, on which state and since when, although the node's one thread is inside
that run.
"""

from __future__ import annotations

from dataclasses import dataclass
import time

from diagnostic_msgs.msg import DiagnosticStatus
from itrs_ros.nodes.ros_common import key_values, RecentTimes


@dataclass
class Running:
    action: str
    state_id: int
    commit: bool
    since: float          # wall clock, s


class RunLog:
    """The simulator's requests: the one running, the number served, the times of recent runs."""

    def __init__(self) -> None:
        self.running: Running | None = None
        self.served = 0
        self.failed = 0
        self.seconds = RecentTimes()          # of the recent physics runs

    def start(self, action: str, state_id: int, commit: bool) -> None:
        self.running = Running(action, int(state_id), bool(commit), time.time())

    def end(self, ok: bool, physics_seconds: float | None = None) -> None:
        """Close the running request; ``physics_seconds`` when it ran the physics."""
        self.running = None
        if ok:
            self.served += 1
        else:
            self.failed += 1
        if physics_seconds is not None:
            self.seconds.add(physics_seconds)

    def status(self, name: str, backend: str, lifecycle: str, active: bool,
               state_id: int | None, physics_runs: int | None) -> DiagnosticStatus:
        """Return the status: OK while the node serves, WARN while it does not."""
        run = self.running
        if not active:
            level, text = DiagnosticStatus.WARN, lifecycle
        elif run is not None:
            started = time.strftime('%H:%M:%S', time.localtime(run.since))
            # a commit of a tried action reuses the trial: no physics, over at once
            level, text = DiagnosticStatus.OK, (
                f"{'committing' if run.commit else 'trying'} {run.action} on state "
                f'{run.state_id} since {started}')
        else:
            level, text = DiagnosticStatus.OK, 'idle'
        return DiagnosticStatus(
            level=level, name=name, message=text, hardware_id=backend,
            values=key_values(
                state_id='none' if state_id is None else state_id,
                physics_runs='not counted' if physics_runs is None else physics_runs,
                served=self.served, failed=self.failed,
                run_seconds_last=self.seconds.last(),
                run_seconds_median=self.seconds.median()))
