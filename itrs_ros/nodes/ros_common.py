"""
What every node of the package shares: QoS, topic endpoints, parameters.

Parameters that mirror a core config dataclass are generated from its declared
settings (``itrs_ros.core.settings``) by :func:`params_of`, so their names, defaults,
ranges and descriptions are the config's own.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass
import statistics
import threading
import time
from typing import Any, Sequence

from diagnostic_msgs.msg import DiagnosticArray, KeyValue
from itrs_ros.core.settings import settings_of
from itrs_ros.nodes.goals import tell
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.action import ActionClient, ActionServer
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.exceptions import (InvalidParameterTypeException, InvalidParameterValueException,
                              ParameterUninitializedException)
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import (DurabilityPolicy, HistoryPolicy, QoSPolicyKind, QoSProfile,
                       ReliabilityPolicy)
from rclpy.qos_overriding_options import InvalidQosOverridesError, QoSOverridingOptions


STATE_DEPTH = 10


def latched_qos(depth: int = STATE_DEPTH) -> QoSProfile:
    """
    Return the QoS of state topics (current grid, features, policy).

    Reliable and transient-local, so a late subscriber still gets the latest message
    (newest last). The history is deeper than 1 because a reliable KEEP_LAST 1 writer overwrites a
    sample a slow reader has not acknowledged yet: the recorder would lose states
    when actions come fast (the replay and synthetic backends commit in milliseconds).
    Consumers key what they receive by state id, so older samples do no harm.
    """
    return QoSProfile(depth=depth, history=HistoryPolicy.KEEP_LAST,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


EVENT_DEPTH = 1000


def key_values(**values) -> list[KeyValue]:
    """Return ``values`` as /diagnostics key-value pairs, each value as text."""
    return [KeyValue(key=k, value=str(v)) for k, v in values.items()]


def status_name(node: Node, what: str) -> str:
    """Return the name of ``node``'s /diagnostics status ``what``, its namespace in it."""
    return f"{node.get_fully_qualified_name().lstrip('/')}: {what}"


def diagnostic_array(node: Node, statuses) -> DiagnosticArray:
    """Return ``statuses`` as one /diagnostics message, stamped now."""
    msg = DiagnosticArray()
    msg.header.stamp = node.get_clock().now().to_msg()
    msg.status.extend(statuses)
    return msg


def publish_status(node: Node, build, callback_group=None):
    """
    Publish ``build()`` (a DiagnosticArray) on /diagnostics once a second; return the publisher.

    Reliable and volatile, as diagnostic_updater publishes; a stop that has shut the
    context down ends a publish quietly.
    """
    publisher = advertise(node, DiagnosticArray, '/diagnostics', volatile_qos())
    node.create_timer(1.0, lambda: tell(node, lambda: publisher.publish(build())),
                      callback_group=callback_group)
    return publisher


class RecentTimes:
    """The last ``size`` durations, for a status's last and median values."""

    def __init__(self, size: int = 200) -> None:
        self._times: deque[float] = deque(maxlen=size)

    def add(self, value: float) -> None:
        self._times.append(float(value))

    def last(self) -> float | str:
        times = list(self._times)        # a snapshot: another thread may add meanwhile
        return round(times[-1], 3) if times else 'none'

    def median(self) -> float | str:
        times = list(self._times)
        return round(statistics.median(times), 3) if times else 'none'


def event_qos(depth: int = EVENT_DEPTH) -> QoSProfile:
    """
    Return the QoS of event streams (decisions, outcomes).

    Reliable and transient-local with a deep history, so a recorder that matches a
    publisher late (discovery takes a few hundred ms, a replayed episode a few ms) still
    receives every event; a subscriber that asks for volatile durability just gets the
    new ones.
    """
    return QoSProfile(depth=depth, history=HistoryPolicy.KEEP_LAST,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


# The policies of every topic endpoint a user may set at start-up through ROS 2's
# standard read-only parameters qos_overrides.<topic>.<publisher|subscription>.<policy>:
# a sensor pipeline that publishes volatile grids needs the subscription's durability.
OVERRIDABLE_POLICIES = (QoSPolicyKind.DURABILITY, QoSPolicyKind.RELIABILITY,
                        QoSPolicyKind.HISTORY, QoSPolicyKind.DEPTH)
QOS_OVERRIDE_HELP = ('QoS of any topic: -p qos_overrides.<topic>.<publisher|subscription>.'
                     '<durability|reliability|history|depth>:=value, e.g. '
                     'qos_overrides./sim/voxel_grid.subscription.durability:=volatile')
# What a subscription's policy can be lowered to, to match a publisher that offers less.
_WEAKER = {'durability': 'volatile', 'reliability': 'best_effort'}


def volatile_qos() -> QoSProfile:
    """
    Return reliable, volatile, the last 10: ROS's default profile.

    As diagnostic_updater publishes ``/diagnostics`` and rcl_lifecycle the transition
    events, so monitors (rqt_runtime_monitor, Foxglove) and the recorder match.
    """
    return QoSProfile(depth=10, history=HistoryPolicy.KEEP_LAST,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.VOLATILE)


def advertise(node: Node, msg_type, topic: str, qos: QoSProfile, **kwargs):
    """Create a publisher whose QoS the qos_overrides parameters can change."""
    return _with_overrides(node.resolve_topic_name(topic), lambda options:
                           node.create_publisher(msg_type, topic, qos,
                                                 qos_overriding_options=options, **kwargs))


def subscribe(node: Node, msg_type, topic: str, callback, qos: QoSProfile, **kwargs):
    """
    Create a subscription whose QoS the qos_overrides parameters can change.

    A publisher whose QoS cannot match (a volatile source for a transient-local
    subscription) is logged with the override that would accept it: DDS otherwise
    drops its messages without a word beyond rclpy's generic warning.
    """
    name = node.resolve_topic_name(topic)

    def on_incompatible(event) -> None:
        policy = QoSPolicyKind(event.last_policy_kind).name.lower()
        fix = _WEAKER.get(policy, "<the publisher's>")
        node.get_logger().warning(
            f'a publisher on {name} offers QoS this subscription cannot match ({policy}); '
            'no message of it is received. To take it, start this node with -p '
            f'qos_overrides.{name}.subscription.{policy}:={fix}')

    events = SubscriptionEventCallbacks(incompatible_qos=on_incompatible)
    return _with_overrides(name, lambda options: node.create_subscription(
        msg_type, topic, callback, qos, qos_overriding_options=options,
        event_callbacks=events, **kwargs))


def _with_overrides(name: str, create):
    try:
        return create(QoSOverridingOptions(OVERRIDABLE_POLICIES))
    except (InvalidQosOverridesError, InvalidParameterTypeException,
            InvalidParameterValueException) as exc:
        raise ValueError(f'qos_overrides.{name}: {exc}') from None
    except RuntimeError as exc:
        # An unknown policy value is a RuntimeError in rclpy; any other (a context shut
        # down by a stop signal mid-construction) is not a bad value.
        if 'QoS override' not in str(exc):
            raise
        raise ValueError(f'qos_overrides.{name}: {exc}') from None


@dataclass(frozen=True)
class Param:
    """A node parameter: name, default, description, optional numeric range."""

    name: str
    default: Any
    description: str
    low: float | None = None
    high: float | None = None

    def help_row(self) -> tuple[str, Any, str]:
        return self.name, self.default, self.description


def params_of(cls: type, names: Sequence[str] | None = None) -> list[Param]:
    """
    Make parameters of the declared settings of a config dataclass (default: all).

    A setting that has no parameter form (a None default without ``none_as``) is left out.
    """
    by_name = {s.name: s for s in settings_of(cls)}
    out = []
    for name in names or list(by_name):
        s = by_name[name]
        default = s.external(s.default)
        if default is None:
            continue
        help_text = s.help + (f' ({s.none_as}: none)' if s.none_as is not None else '')
        if s.choices is not None:
            help_text += f": one of {', '.join(map(str, s.choices))}"
        low = s.low
        if s.none_as is not None and low is not None:
            low = min(low, s.none_as)   # the stand-in for None is a valid value too
        out.append(Param(name, default, help_text, low, s.high))
    return out


def declare(node: Node, params: list[Param], read_only: bool = True) -> dict[str, Any]:
    """
    Declare every parameter with a descriptor; return the values in force.

    By default every parameter is read-only: a node reads its parameters once, as it
    starts, so a change at run time (``ros2 param set``) is refused with rclpy's
    read-only reason instead of being accepted and ignored. Start-up values (``-p``,
    ``--params-file``) apply as usual. A managed node that reads them again at each
    configure transition declares them writable and refuses changes itself while
    they would be ignored.
    """
    values = {}
    for p in params:
        descriptor = ParameterDescriptor(description=p.description, read_only=read_only)
        if (p.low is not None or p.high is not None) and not isinstance(p.default, bool):
            if isinstance(p.default, int):
                low = int(p.low) if p.low is not None else -2**63
                high = int(p.high) if p.high is not None else 2**63 - 1
                descriptor.integer_range = [IntegerRange(from_value=low, to_value=high, step=0)]
            elif isinstance(p.default, float):
                low = float(p.low) if p.low is not None else -float('inf')
                high = float(p.high) if p.high is not None else float('inf')
                descriptor.floating_point_range = [
                    FloatingPointRange(from_value=low, to_value=high, step=0.0)]
        if isinstance(p.default, list) and not p.default:
            # an empty list has no type to infer: declare a string array, unset = []
            node.declare_parameter(p.name, Parameter.Type.STRING_ARRAY, descriptor)
            values[p.name] = value_of(node, p.name)
            continue
        try:
            node.declare_parameter(p.name, p.default, descriptor)
        except (InvalidParameterValueException, InvalidParameterTypeException) as exc:
            raise ValueError(f'parameter {p.name}: {exc}') from None
        values[p.name] = node.get_parameter(p.name).value
    return values


def value_of(node: Node, name: str) -> Any:
    """Return a declared parameter's value; a string array never set is []."""
    try:
        value = node.get_parameter(name).value
    except ParameterUninitializedException:
        return []
    return list(value) if isinstance(value, (list, tuple)) else value


def fill_outcome(msg, outcome) -> None:
    """
    Copy an Outcome's results into a Simulate response or an Outcome message.

    Only the fields both share; ``outcome`` is an ``itrs_ros.core.simulator.Outcome``.
    """
    msg.reward = float(outcome.reward)
    msg.boxes_unloaded = int(outcome.boxes_unloaded)
    msg.boxes_dropped = int(outcome.boxes_dropped)
    msg.damage = float(outcome.damage)
    msg.next_state_id = int(outcome.next_state_id)
    msg.trailer_empty = bool(outcome.trailer_empty)


# A Simulate, Reset or describe answer whose message starts with one of these says that
# this simulator cannot serve now (its backend failed, or it is not active): the request
# itself may be sound, so a pool sets the simulator aside and retries elsewhere.
SIMULATOR_FAILURE = 'simulator failure'
SIMULATOR_INACTIVE = 'simulator inactive'


def simulator_cannot_serve(message: str) -> bool:
    return message.startswith((SIMULATOR_FAILURE, SIMULATOR_INACTIVE))


class GaveUp(TimeoutError):
    """The wait for an answer was given up: its server restarted, or its caller is done."""


def when_restarted(node, client):
    """
    Return a ``give_up`` for :func:`answer_within` that fires when the server restarts.

    A process killed and started again (a respawn) is listed twice until the dead one's
    DDS lease runs out (about 20 s), and a request sent before the new one was listed
    went to the dead one. One started again after that is listed as gone, then back.
    Made before the request is sent: it counts the servers then.
    """
    servers = node.count_services(client.srv_name)
    fewest = [servers]

    def restarted() -> str | None:
        now = node.count_services(client.srv_name)
        fewest[0] = min(fewest[0], now)
        if now > servers or fewest[0] < servers <= now:
            return f'{client.srv_name} restarted before it answered'
        return None
    return restarted


# Seconds a new service client waits, once its service shows up, before its first
# request. A server answers only once its reply writer has matched the client's reply
# reader, and a request sent the moment the service shows up can beat that match (seen
# in CI: a lifecycle get_state, a recorder/status, no answer in 30 s);
# config/fastdds_profiles.xml makes the server wait for the match, this keeps it short.
NEW_CLIENT_SETTLES = 0.3


def stop_spinning(executor, spinner: threading.Thread, timeout: float = 10.0) -> bool:
    """
    Shut ``executor`` down and wait for ``spinner``, the thread spinning it, to end.

    Destroy the executor's nodes only after this. rclpy 7.1.6's ``Executor.shutdown``
    returns at once; a node destroyed while the spinner still holds its handles is
    destroyed later by the spinner, with the GIL held. Once the node's context had
    been shut down as well, that destroy was seen to spin in Fast DDS's participant
    teardown and stall every thread of the process (pytest's own timeout too).
    Returns whether the spinner ended within ``timeout`` s.
    """
    executor.shutdown(timeout_sec=timeout)
    spinner.join(timeout)
    return not spinner.is_alive()


def destroy_actions(node: Node) -> None:
    """
    Destroy the action servers and clients of ``node``: call it before ``destroy_node``.

    rclpy's ``Node.destroy_node`` leaves them alive, and each holds the node's handle:
    the node then stays in the graph, and its DDS participant is destroyed only when the
    interpreter's finalization collects them, outside every bound of the stop (a
    middleware teardown stuck there held a stopped simulator for 20 s).
    """
    for waitable in list(node.waitables):
        if isinstance(waitable, (ActionServer, ActionClient)):
            waitable.destroy()


def answer_within(client, request, timeout: float, give_up=None):
    """
    Send ``request`` on ``client``; return its answer, or raise TimeoutError.

    Meant for a callback that waits while other threads of a multi-threaded executor
    take the answer. A request that gets no answer in time is dropped from the client.
    ``give_up`` (a callable returning a reason, or None to go on) is asked while the
    request waits; a reason drops the request and raises GaveUp with it.
    """
    done = threading.Event()
    future = client.call_async(request)
    future.add_done_callback(lambda _f: done.set())
    # Poll as well: a request failed while the node stops completes its future without
    # running the done callback (the executor no longer spins).
    deadline = time.monotonic() + timeout
    while not future.done() and time.monotonic() < deadline:
        done.wait(0.05)
        reason = give_up() if give_up is not None and not future.done() else None
        if reason:
            client.remove_pending_request(future)
            raise GaveUp(reason)
    if not future.done():
        client.remove_pending_request(future)
        raise TimeoutError(f'no answer from {client.srv_name} within {timeout:g} s')
    return future.result()
