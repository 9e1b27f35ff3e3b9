"""
Services served by more than one node: a simulator started twice in one namespace.

Every server of a service runs every request: two simulator nodes in one namespace run
each trial and commit twice, and the caller takes the first answer, whichever world it
came from. A killed server stays listed beside its respawned successor until its DDS
lease runs out, so only a doubling that outlasts a grace refuses work.
"""

from __future__ import annotations

import time
from typing import Callable

from itrs_ros.nodes.ros_common import Param
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup

DUPLICATE_GRACE = Param(
    'duplicate_grace', 30.0, 's a simulator may have more than one sim/simulate server '
    'before its work is refused (a respawned one is listed beside the dead one until the '
    "dead one's DDS lease, 20 s by default, runs out)", 0.0, 3600.0)


class DoubledServers:
    """
    Count the servers of watched services; refuse ``work`` while one is doubled too long.

    ``grace()`` gives the seconds allowed (read each time: a parameter). ``watch(name)``
    is called periodically, from one thread.
    """

    def __init__(self, node, grace: Callable[[], float], work: str):
        self.node = node
        self.grace = grace
        self.work = work
        # service -> (its servers, since when it has had more than one)
        self._doubled: dict[str, tuple[int, float]] = {}
        self._said: set[str] = set()         # ... and the error was logged

    def watch_every(self, name: str, period: float = 1.0) -> None:
        """Call ``watch(name)`` every ``period`` s, in a callback group of its own."""
        self.node.create_timer(period, lambda: self.watch(name),
                               callback_group=MutuallyExclusiveCallbackGroup())

    def watch(self, name: str) -> None:
        """Count the servers of ``name`` now; log once a doubling outlasts the grace."""
        servers = self.node.count_services(name)
        before = self._doubled.get(name)
        if servers > 1:
            since = before[1] if before else time.monotonic()
            self._doubled[name] = (servers, since)
            if self._too_long(since) and name not in self._said:
                self._said.add(name)
                self.node.get_logger().error(f'{self.status(name)[1]}; {self.work} are '
                                             'refused until one server is left')
        elif before is not None:
            del self._doubled[name]
            if name in self._said:
                self._said.discard(name)
                self.node.get_logger().info(f'{name} has one server again: {self.work} are '
                                            'accepted')

    def status(self, name: str) -> tuple[bool, str] | None:
        """(refused, why) while ``name`` has more than one server, else None."""
        entry = self._doubled.get(name)        # one read: watch() runs on another thread
        if entry is None:
            return None
        servers, since = entry
        return (self._too_long(since),
                f'{servers} nodes serve {name} (for {time.monotonic() - since:.0f} s): each '
                'runs every request, and the first answer is taken whichever world it came '
                'from; stop all but one')

    def refusal(self) -> str | None:
        """Return why work is refused (a service doubled too long), or None."""
        for name in list(self._doubled):
            status = self.status(name)
            if status is not None and status[0]:
                return status[1]
        return None

    def _too_long(self, since: float) -> bool:
        return time.monotonic() - since >= float(self.grace())
