"""The Simulator protocol over ROS 2: a remote simulator node seen through its
``Simulate`` / ``Reset`` services and its features topic.

The ITRS loop (``itrs_ros.itrs``) runs unchanged over this adapter inside the trainer
node, and the decision node drives unload episodes with it. Calls block the calling
thread (never the executor's): the node must be spun by another thread, e.g. a
MultiThreadedExecutor. Every call has a timeout; a call that times out or fails in the
simulator is retried ``retries`` times and then raises ``SimulatorUnavailable``, so no
outcome is ever half-recorded by the caller.
"""

from __future__ import annotations

import threading
import time
from typing import Sequence

import numpy as np
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.node import Node

from itrs_msgs.msg import Features
from itrs_msgs.srv import Reset, Simulate
from itrs_ros.ros_common import latched_qos
from itrs_ros.simulator import Outcome


class SimulatorUnavailable(RuntimeError):
    """The simulator did not answer (or failed) within the timeout on every try."""


class RosSimulator:
    def __init__(self, node: Node, action_names: Sequence[str], *, simulate_service: str = 'sim/simulate',
                 reset_service: str = 'sim/reset', features_topic: str = 'perception/features',
                 timeout: float = 120.0, retries: int = 2, features_timeout: float = 60.0):
        self.node = node
        self._names = tuple(action_names)
        self.timeout = float(timeout)
        self.retries = int(retries)
        self.features_timeout = float(features_timeout)
        group = ReentrantCallbackGroup()
        self._simulate = node.create_client(Simulate, simulate_service, callback_group=group)
        self._reset = node.create_client(Reset, reset_service, callback_group=group)
        self._features: dict[int, np.ndarray] = {}
        self._latest: Features | None = None
        self._cond = threading.Condition()
        node.create_subscription(Features, features_topic, self._on_features, latched_qos(),
                                 callback_group=group)
        self._state_id: int | None = None
        self._done = False
        self.calls = 0
        self.failures = 0

    # -- the Simulator protocol --------------------------------------------------------
    @property
    def action_names(self) -> Sequence[str]:
        return self._names

    @property
    def state_id(self) -> int:
        if self._state_id is None:
            self._state_id = int(self._wait_features(None).state_id)
        return self._state_id

    @property
    def done(self) -> bool:
        return self._done

    def reset(self, seed: int) -> int:
        answer = self._call(self._reset, Reset.Request(seed=int(seed)), 'Reset')
        if not answer.success:
            raise ValueError(f'reset rejected: {answer.message}')
        self._state_id = int(answer.state_id)
        self._done = False
        return self._state_id

    def observe(self) -> np.ndarray:
        return self._vector(self._wait_features(self.state_id))

    def restore(self, state_id: int) -> None:
        """Continue from ``state_id`` (a resumed training loop): the simulator node
        serves any state it still knows, and its features topic keeps the recent ones."""
        self._state_id = int(state_id)
        self._done = False

    def simulate(self, state_id: int, action: int, commit: bool = False) -> Outcome:
        request = Simulate.Request(state_id=int(state_id), action=int(action), commit=bool(commit))
        answer = self._call(self._simulate, request, 'Simulate')
        if not answer.success:
            raise ValueError(answer.message)
        outcome = Outcome(state_id=int(state_id), action=int(action), reward=float(answer.reward),
                          boxes_unloaded=int(answer.boxes_unloaded), boxes_dropped=int(answer.boxes_dropped),
                          damage=float(answer.damage), next_state_id=int(answer.next_state_id),
                          trailer_empty=bool(answer.trailer_empty), committed=bool(commit),
                          wall_seconds=float(answer.wall_seconds))
        if commit:
            self._state_id = outcome.next_state_id
            self._done = outcome.trailer_empty
        return outcome

    # -- plumbing ------------------------------------------------------------------------
    def latest_features(self, state_id: int | None = None, timeout: float | None = None) -> Features:
        """The Features message of ``state_id`` (None: whatever is latest)."""
        return self._wait_features(state_id, timeout)

    def _on_features(self, msg: Features) -> None:
        with self._cond:
            self._latest = msg
            self._features[int(msg.state_id)] = msg
            while len(self._features) > 256:   # bounded: old states are not asked for again
                self._features.pop(next(iter(self._features)))
            self._cond.notify_all()

    def _wait_features(self, state_id: int | None, timeout: float | None = None) -> Features:
        timeout = self.features_timeout if timeout is None else timeout
        with self._cond:
            ok = self._cond.wait_for(
                lambda: (self._latest is not None) if state_id is None else (state_id in self._features),
                timeout=timeout)
            if not ok:
                raise SimulatorUnavailable(f'no Features for state {state_id} within {timeout} s')
            return self._latest if state_id is None else self._features[state_id]

    @staticmethod
    def _vector(msg: Features) -> np.ndarray:
        if len(msg.vector) == 0:
            raise ValueError(f'Features of state {msg.state_id} carry an empty vector')
        return np.asarray(msg.vector, dtype=np.float32)

    def _call(self, client, request, what: str):
        last = ''
        for attempt in range(1 + self.retries):
            self.calls += 1
            if not client.wait_for_service(timeout_sec=min(self.timeout, 30.0)):
                last = f'{what} service {client.srv_name} not available'
            else:
                done = threading.Event()
                future = client.call_async(request)
                future.add_done_callback(lambda _f: done.set())
                if done.wait(self.timeout):
                    answer = future.result()
                    if answer is not None and (answer.success or not answer.message.startswith('simulator failure')):
                        return answer
                    last = answer.message if answer is not None else 'empty answer'
                else:
                    client.remove_pending_request(future)
                    last = f'no {what} answer within {self.timeout} s'
            self.failures += 1
            self.node.get_logger().warning(f'{what} attempt {attempt + 1} failed: {last}')
            time.sleep(min(1.0, 0.1 * 2 ** attempt))
        raise SimulatorUnavailable(f'{what} failed after {1 + self.retries} attempts: {last}')
