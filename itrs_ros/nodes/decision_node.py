"""
The decision node: runs the trained policy online.

Subscribes a Features topic and publishes one ``decision/action`` (itrs_msgs/Decision)
per state. Loads the policy file at start (if present) and again whenever the trainer
announces a new one on ``itrs/policy_updated`` (std_msgs/String: the file's path).
``decision/run_episode`` (std_srvs/Trigger) drives an unload episode: it commits its
decisions to the simulator until the trailer is empty or ``max_episode_steps``; with
``avoid_idle_repeats`` an action that unloaded no box is not committed again until one is.
The ``decision/unload`` action (itrs_msgs/action/Unload) runs the same episode with
feedback after each committed action, and can be cancelled between actions.

It is a managed (lifecycle) node: while it is not active it publishes no decision and
refuses episodes, so a supervisor can hold the robot's decisions back without stopping
the process; an episode running when it is deactivated ends after its current action.

For RViz and Foxglove, and only while someone subscribes, each decision is also drawn
on ``decision/markers`` (visualization_msgs/MarkerArray): the pick point and plunger
footprint, or the sweep zone, with the action's name and leaf as text. Once a second
``/diagnostics`` carries the node's status, ``decision: policy``: the policy it decides
with, a newer file it could not load, the decisions made and their latency, and the
episode running.
"""

from __future__ import annotations

# First, so that a stop signal during the imports below ends the process cleanly.
from itrs_ros.nodes import early_stop  # noqa: F401, I202

import json  # noqa: I100  (after early_stop, on purpose)
from pathlib import Path
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from itrs_msgs.action import Unload
from itrs_msgs.msg import Decision, Features
from itrs_ros.core.policy import Policy
from itrs_ros.nodes import visuals
from itrs_ros.nodes.doubled_servers import DoubledServers, DUPLICATE_GRACE
from itrs_ros.nodes.goals import end_goal, goal_server, tell
from itrs_ros.nodes.managed import AUTOSTART, ManagedNode
from itrs_ros.nodes.node_main import NodeStopping, run_node
from itrs_ros.nodes.ros_common import (advertise, diagnostic_array, event_qos, key_values,
                                       latched_qos, Param, publish_status, RecentTimes,
                                       status_name, subscribe)
from itrs_ros.nodes.simulator_client import RosSimulator, simulate_service
from itrs_ros.nodes.visual_geometry import action_shapes
import numpy as np
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from std_msgs.msg import String
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

FIRST_FEATURES_TIMEOUT = 60.0    # s: a node started just before its first episode
MAX_EPISODE_STEPS = 100000       # the largest max_episode_steps, and Unload's max_steps

FEATURES_TOPIC = Param('features_topic', 'perception/features', 'Features topic to decide on')
# read at each configure transition (settable while the node is unconfigured)
PARAMS = [
    Param('policy_path', 'runs/policy.json', 'policy file written by the trainer'),
    Param('max_episode_steps', 200, 'run_episode stops after this many committed actions',
          1, MAX_EPISODE_STEPS),
    Param('simulate_timeout', 120.0, 'seconds to wait for one Simulate answer', 0.1, 86400.0),
    Param('avoid_idle_repeats', False, 'run_episode: an action that unloaded no box is not '
          "committed again until a box is unloaded (the leaf's best other action instead); "
          'the episode ends when every action unloaded nothing (for a backend with boxes: '
          'the synthetic problem unloads none)'),
    DUPLICATE_GRACE,
]


def decision_message(features: Features, decision, policy_id: str, latency_ms: float) -> Decision:
    msg = Decision()
    msg.header = features.header
    msg.state_id = features.state_id
    msg.action = decision.action
    msg.action_name = decision.action_name
    msg.leaf = decision.leaf
    msg.expected_reward = float(decision.expected_reward)
    msg.resolved = decision.resolved
    msg.leaf_counts = [int(c) for c in decision.counts]
    msg.leaf_means = [float(m) for m in decision.means]
    msg.policy_id = policy_id
    msg.latency_ms = float(latency_ms)
    return msg


def decision_markers(features: Features, decision) -> MarkerArray:
    """Return the chosen action drawn where it acts, with its name and leaf."""
    p = features.pick_point
    shapes = action_shapes(decision.action_name, decision.leaf, (p.x, p.y, p.z),
                           features.pick_valid)
    return visuals.marker_array(shapes, features.header, 'decision')


class DecisionNode(ManagedNode):
    """
    Features in, one Decision per state out; unload episodes on request: a managed node.

    configure loads the policy file, activate lets decisions out and episodes start,
    deactivate holds them back (an episode running ends after its current action),
    cleanup drops the policy.
    """

    role = 'decision node'
    holds_back = 'no decisions and no episodes'
    running_ends = 'the running episode ends after its current action'

    def __init__(self):
        super().__init__('decision', PARAMS, [FEATURES_TOPIC])
        self.policy: Policy | None = None
        self._policy_lock = threading.Lock()
        self.pub = advertise(self, Decision, 'decision/action', event_qos())
        self.markers = visuals.VisualTopic(self, MarkerArray, 'decision/markers', latched_qos())
        subscribe(self, Features, self.params['features_topic'], self.on_features,
                  latched_qos())
        subscribe(self, String, 'itrs/policy_updated', self.on_policy_updated, latched_qos())
        self.create_service(Trigger, 'decision/run_episode', self.on_run_episode,
                            callback_group=MutuallyExclusiveCallbackGroup())
        self._episode_lock = threading.Lock()
        self.unload_action = goal_server(self, Unload, 'decision/unload', self.execute_unload,
                                         self.refuse_unload_goal)
        self.sim = None
        self._newest: Features | None = None     # the simulator's current state, as last published
        self._newest_cond = threading.Condition()
        self._aborted = False
        # the simulator the episodes commit to, served by one node only
        self.doubled = DoubledServers(self, lambda: self.params['duplicate_grace'], 'episodes')
        self.doubled.watch_every(simulate_service(self))
        self._decided = 0
        self._latency_ms = RecentTimes()
        self._last_decision: tuple[int, str] | None = None
        self._load_error: str | None = None       # the newest file that would not load
        self._episode_steps: tuple[int, int] | None = None
        publish_status(self, self.diagnostics, MutuallyExclusiveCallbackGroup())
        self.autostart()

    # -- lifecycle transitions -----------------------------------------------------------
    def configure(self) -> None:
        self._load_error = None
        self.load_policy(self.params['policy_path'])
        if self.sim is not None:
            self.sim.timeout = float(self.params['simulate_timeout'])

    def release(self) -> None:
        with self._policy_lock:
            self.policy = None

    def on_activate(self, state):
        result = super().on_activate(state)
        self.get_logger().info(
            f"ready: policy {'loaded' if self.policy else 'not yet available'}")
        with self._newest_cond:
            newest = self._newest
        if newest is not None:
            self.publish_decision(newest)        # the state the robot faces now
        return result

    def work_running(self) -> bool:
        return self._episode_lock.locked()

    def _not_serving(self) -> str | None:
        return (self.refusal() or ('no policy loaded' if self.policy is None else None)
                or self.doubled.refusal())

    def load_policy(self, path: str) -> bool:
        if not Path(path).is_file():
            return False
        try:
            policy = Policy.load(path)
        except (ValueError, OSError, KeyError) as exc:
            self._load_error = f'cannot load policy {path}: {exc}'
            self.get_logger().error(self._load_error)
            return False
        with self._policy_lock:
            self.policy = policy
            self._load_error = None
        self.get_logger().info(f'policy {policy.policy_id} loaded from {path} '
                               f'({policy.tree.n_leaves} leaves)')
        return True

    def diagnostics(self) -> DiagnosticArray:
        """Return the node's status: the policy it decides with, and what it has decided."""
        with self._policy_lock:
            policy, error = self.policy, self._load_error
        episode, refusal = self._episode_steps, self.doubled.refusal()
        if not self.active:
            level, text = DiagnosticStatus.WARN, self.lifecycle_label
        elif policy is None:
            level, text = DiagnosticStatus.WARN, error or 'no policy loaded'
        elif refusal is not None:
            level, text = DiagnosticStatus.WARN, refusal
        elif error is not None:
            level, text = DiagnosticStatus.WARN, (
                f'deciding with policy {policy.policy_id}; the newest file was not taken: '
                f'{error}')
        elif episode is not None:
            level, text = DiagnosticStatus.OK, (
                f'episode running: {episode[0]} of at most {episode[1]} actions committed')
        else:
            level, text = DiagnosticStatus.OK, f'deciding with policy {policy.policy_id}'
        last = self._last_decision
        return diagnostic_array(self, [DiagnosticStatus(
            level=level, name=status_name(self, 'policy'), message=text, values=key_values(
                policy_id=policy.policy_id if policy is not None else 'none',
                leaves=policy.tree.n_leaves if policy is not None else 'none',
                policy_path=self.params['policy_path'], decisions=self._decided,
                last_state_id=last[0] if last else 'none',
                last_action=last[1] if last else 'none',
                latency_ms_median=self._latency_ms.median()))])

    def on_policy_updated(self, msg: String) -> None:
        if self.configured:          # configure loads the newest file anyway
            self.load_policy(msg.data or self.params['policy_path'])

    def decide(self, features: Features, avoid=(), policy: Policy | None = None):
        if policy is None:
            with self._policy_lock:
                policy = self.policy
        if policy is None:
            return None, ''
        if len(features.vector) == 0:
            raise ValueError(f'Features of state {features.state_id} have an empty vector')
        return (policy.decide(np.asarray(features.vector, dtype=np.float32), avoid),
                policy.policy_id)

    def on_features(self, features: Features) -> None:
        t0 = time.perf_counter()
        # A late subscription gets the latched history oldest first: keep the newest.
        stamp = (features.header.stamp.sec, features.header.stamp.nanosec)
        with self._newest_cond:
            newest = self._newest
            if newest is None or stamp >= (newest.header.stamp.sec, newest.header.stamp.nanosec):
                self._newest = features
                self._newest_cond.notify_all()
        if self.active:
            self.publish_decision(features, t0)

    def publish_decision(self, features: Features, t0: float | None = None) -> None:
        """Decide on ``features`` and publish the Decision (and its markers)."""
        t0 = time.perf_counter() if t0 is None else t0
        stamp = (features.header.stamp.sec, features.header.stamp.nanosec)
        try:
            decision, policy_id = self.decide(features)
        except ValueError as exc:
            self.get_logger().error(f'no decision for state {features.state_id}: {exc}')
            return
        if decision is None:
            self.get_logger().warning('no policy loaded yet: no decision',
                                      throttle_duration_sec=10.0)
            return
        latency_ms = (time.perf_counter() - t0) * 1e3
        self.pub.publish(decision_message(features, decision, policy_id, latency_ms))
        self._decided += 1
        self._latency_ms.add(latency_ms)
        self._last_decision = (int(features.state_id), decision.action_name)
        self.markers.offer((features.state_id, stamp, policy_id),
                           lambda: decision_markers(features, decision))

    # -- unload episodes -----------------------------------------------------------------
    def on_run_episode(self, request: Trigger.Request, response: Trigger.Response):
        reason = self._not_serving()
        if reason is not None:
            response.success, response.message = False, reason
            return response
        summary, failure = self._episode()
        if summary is None:
            response.success, response.message = False, failure
            return response
        response.success, response.message = _episode_answer(summary)
        return response

    def _episode(self, max_steps: int | None = None, on_step=None) -> tuple[dict | None, str]:
        """Run an episode; return (its summary, '') or (None, why it failed)."""
        try:
            with self._episode_lock:
                try:
                    return self.run_episode(max_steps, on_step), ''
                finally:
                    self._episode_steps = None
        # RuntimeError: NodeStopping, SimulatorUnavailable, and rclpy's RCLError once a
        # stop has shut the context down under the episode (seen in CI: "failed to check
        # service availability", raised out of the service callback)
        except (ValueError, RuntimeError) as exc:
            failure = f'episode failed: {exc}'
            if self.context.ok():
                self.get_logger().error(failure)
            return None, failure

    def refuse_unload_goal(self, goal: Unload.Goal) -> str | None:
        if goal.max_steps > MAX_EPISODE_STEPS:
            return f'max_steps must be at most {MAX_EPISODE_STEPS}, got {goal.max_steps}'
        reason = self._not_serving()
        if reason is not None:
            return reason
        if self._episode_lock.locked():
            return 'an episode is running'
        return None

    def execute_unload(self, goal_handle) -> Unload.Result:
        """Run an Unload goal: run_episode with feedback after each action, cancellable."""
        result = Unload.Result()

        def on_step(step: dict) -> bool:
            feedback = Unload.Feedback(**step)
            if not tell(self, lambda: goal_handle.publish_feedback(feedback)):
                return True                   # the node is stopping: end after this action
            return goal_handle.is_cancel_requested

        summary, failure = self._episode(int(goal_handle.request.max_steps) or None, on_step)
        if summary is None:
            result.success, result.message = False, failure
            end_goal(self, goal_handle, 'failed')
            return result
        result.success, result.message = _episode_answer(summary)
        result.steps, result.boxes_unloaded = summary['steps'], summary['boxes_unloaded']
        result.boxes_dropped, result.trailer_empty = (summary['boxes_dropped'],
                                                      summary['trailer_empty'])
        end_goal(self, goal_handle, 'cancelled' if summary['cancelled'] else
                 'failed' if summary['deactivated'] else 'succeeded')
        return result

    def abort_waits(self) -> None:
        """End the episode's waits for Features (called while the node stops)."""
        with self._newest_cond:
            self._aborted = True
            self._newest_cond.notify_all()
        if self.sim is not None:
            self.sim.abort_waits()

    def run_episode(self, max_steps: int | None = None, on_step=None) -> dict:
        """
        Commit the policy's decisions until the trailer is empty or ``max_steps``.

        ``on_step(step)`` gets each committed action's counts (Unload's feedback fields)
        and returns True to end the episode there (``cancelled`` in the summary).
        """
        if max_steps is None:
            max_steps = int(self.params['max_episode_steps'])
        with self._policy_lock:
            policy = self.policy     # the episode's, whatever a new file or a cleanup does
        if policy is None:
            raise ValueError('no policy loaded')
        if self.sim is None:
            # the simulator's own action set, which each episode's policy must match
            self.sim = RosSimulator(self, (), features_topic=self.params['features_topic'],
                                    timeout=float(self.params['simulate_timeout']))
        steps, unloaded, dropped, reward, actions = 0, 0, 0, 0.0, {}
        t0 = time.monotonic()
        sim = self.sim
        # Checked before the first commit: a policy of another action set would commit
        # its action k as the simulator's action k.
        served = tuple(sim.action_names)
        if tuple(policy.action_names) != served:
            raise ValueError(f'policy {policy.policy_id} decides between '
                             f'{list(policy.action_names)}, the simulator serves '
                             f'{list(served)}: no action committed')
        with self._newest_cond:                # the state the simulator holds now
            wait = FIRST_FEATURES_TIMEOUT
            if not self._newest_cond.wait_for(
                    lambda: self._aborted or self._newest is not None, wait):
                raise ValueError(
                    f"no Features on {self.params['features_topic']} within {wait:.0f} s")
            if self._aborted:
                raise NodeStopping('the node is stopping')
            features = self._newest
        start = int(features.state_id)
        empty = stalled = cancelled = deactivated = False
        # A deterministic policy on a scene its action leaves as it was would commit that
        # action again and again (a sweep of a clear floor): such actions sit out until a
        # box is unloaded.
        idle: set[int] = set()
        overrides = 0
        n_actions = len(policy.action_names)
        while steps < max_steps and not empty:
            self._episode_steps = (steps, max_steps)
            if not self.active:
                deactivated = True
                break
            decision, _ = self.decide(features, idle, policy)
            if decision.overridden:
                overrides += 1
                self.get_logger().info(
                    f'state {features.state_id}: {sorted(idle)} unloaded nothing, '
                    f'committing {decision.action_name} instead')
            outcome = sim.simulate(int(features.state_id), decision.action, commit=True)
            steps += 1
            unloaded += outcome.boxes_unloaded
            dropped += outcome.boxes_dropped
            reward += outcome.reward
            actions[decision.action_name] = actions.get(decision.action_name, 0) + 1
            empty = outcome.trailer_empty
            if on_step is not None and on_step({
                    'steps': steps, 'state_id': int(features.state_id),
                    'action_name': decision.action_name, 'reward': float(outcome.reward),
                    'boxes_unloaded': unloaded, 'boxes_dropped': dropped,
                    'trailer_empty': empty}):
                cancelled = not empty
                break
            if self.params['avoid_idle_repeats']:
                idle = idle | {decision.action} if outcome.boxes_unloaded == 0 else set()
                if len(idle) == n_actions and not empty:
                    stalled = True
                    self.get_logger().warning(
                        f'state {outcome.next_state_id}: no action unloaded a box; '
                        'the episode ends')
                    break
            # Decide on the perception of exactly the state the commit led to, never on
            # an older one (that would commit from the past and count boxes twice).
            if not empty:
                features = sim.latest_features(outcome.next_state_id)
        return {'start_state_id': start, 'steps': steps, 'boxes_unloaded': unloaded,
                'boxes_dropped': dropped, 'trailer_empty': empty, 'stalled': stalled,
                'cancelled': cancelled, 'deactivated': deactivated,
                'idle_overrides': overrides,
                'mean_reward': reward / max(steps, 1), 'actions': actions,
                'boxes_per_action': unloaded / max(steps, 1), 'seconds': time.monotonic() - t0}


def _episode_answer(summary: dict) -> tuple[bool, str]:
    """Return (success, message) of an episode; one the node's deactivation ended fails."""
    if summary['deactivated']:
        return False, (f'episode ended: the decision node was deactivated after '
                       f"{summary['steps']} committed actions: {json.dumps(summary)}")
    return True, json.dumps(summary)


def main(argv=None) -> int:
    from itrs_ros.nodes.dispatch_executor import DispatchExecutor
    return run_node(DecisionNode, prog='decision', argv=argv,
                    description='Decision node: Features -> Decision with the trained tree '
                                'policy.',
                    parameters=[p.help_row() for p in [FEATURES_TOPIC, *PARAMS, AUTOSTART]],
                    executor_factory=lambda: DispatchExecutor(num_threads=3))
