"""What every node of the package shares: QoS profiles and parameter declaration."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.exceptions import ParameterUninitializedException
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy


STATE_DEPTH = 10


def latched_qos(depth: int = STATE_DEPTH) -> QoSProfile:
    """State topics (current grid, current features, current policy): reliable and
    transient-local, so a late subscriber still gets the latest message (newest last).

    The history is deeper than 1 because a reliable KEEP_LAST 1 writer overwrites a
    sample a slow reader has not acknowledged yet: the recorder would lose states
    when actions come fast (the replay and synthetic backends commit in milliseconds).
    Consumers key what they receive by state id, so older samples do no harm."""
    return QoSProfile(depth=depth, history=HistoryPolicy.KEEP_LAST,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


EVENT_DEPTH = 1000


def event_qos(depth: int = EVENT_DEPTH) -> QoSProfile:
    """Event streams (decisions, outcomes): reliable and transient-local with a deep
    history, so a recorder that matches a publisher late (discovery takes a few hundred
    ms, a replayed episode a few ms) still receives every event; a subscriber that asks
    for volatile durability just gets the new ones."""
    return QoSProfile(depth=depth, history=HistoryPolicy.KEEP_LAST,
                      reliability=ReliabilityPolicy.RELIABLE,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL)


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


def declare(node: Node, params: list[Param]) -> dict[str, Any]:
    """Declare every parameter with a descriptor; return the values in force."""
    values = {}
    for p in params:
        descriptor = ParameterDescriptor(description=p.description)
        if p.low is not None and isinstance(p.default, bool) is False:
            if isinstance(p.default, int):
                descriptor.integer_range = [IntegerRange(from_value=int(p.low), to_value=int(p.high), step=0)]
            elif isinstance(p.default, float):
                descriptor.floating_point_range = [FloatingPointRange(from_value=float(p.low),
                                                                      to_value=float(p.high), step=0.0)]
        if isinstance(p.default, list) and not p.default:
            # an empty list has no type to infer: declare a string array, unset = []
            node.declare_parameter(p.name, Parameter.Type.STRING_ARRAY, descriptor)
            try:
                values[p.name] = list(node.get_parameter(p.name).value)
            except ParameterUninitializedException:
                values[p.name] = []
            continue
        node.declare_parameter(p.name, p.default, descriptor)
        values[p.name] = node.get_parameter(p.name).value
    return values


def fill_outcome(msg, outcome) -> None:
    """Copy an itrs_ros.core.simulator.Outcome's results into a Simulate response or an
    Outcome message (the fields both share)."""
    msg.reward = float(outcome.reward)
    msg.boxes_unloaded = int(outcome.boxes_unloaded)
    msg.boxes_dropped = int(outcome.boxes_dropped)
    msg.damage = float(outcome.damage)
    msg.next_state_id = int(outcome.next_state_id)
    msg.trailer_empty = bool(outcome.trailer_empty)
