"""
The episode recorder: what the graph says, written to a rosbag2 bag.

The bag is mcap by default (sqlite3 as an option), written with ``rosbags``: voxel
grids, features, decisions and simulator outcomes, the itrs_msgs definitions
included, the visual topics (point cloud, boxes, depth image, markers) that
Foxglove draws, ``/diagnostics``, and the managed nodes' lifecycle transition events
(a pool's further simulators' with ``simulators``). Messages are taken as serialised CDR
(raw subscriptions) and stored unchanged. ``recorder/status`` (std_srvs/Trigger) says
how many messages each topic has so far and how many publishers each has matched, so a
caller can wait until the recorder has matched the publishers it needs (the lifecycle
manager's ``wait_for_recorder`` does); ``recorder/stop`` closes the bag; so does
shutting the node down (SIGINT/SIGTERM), and so does the cleanup transition: the
recorder is a managed node (``RecorderNode``), whose next configure opens a new bag.
Every ``checkpoint_period`` s what was recorded is put on disk: a recorder killed
before it closes the bag loses at most that much, and ``itrs_cli recover-bag`` writes
the rest to a complete bag.
"""

from __future__ import annotations

# First, so that a stop signal during the imports below ends the process cleanly.
from itrs_ros.nodes import early_stop  # noqa: F401, I202

from collections import deque  # noqa: I100  (after early_stop, on purpose)
import json
from pathlib import Path
import time

from diagnostic_msgs.msg import DiagnosticArray
from itrs_msgs.msg import Decision, Features, Outcome, VoxelGrid
from itrs_ros.nodes.bag_writer import BagWriter, STORAGES, TOPICS
from itrs_ros.nodes.managed import AUTOSTART, ManagedNode
from itrs_ros.nodes.node_main import run_node
from itrs_ros.nodes.ros_common import event_qos, latched_qos, Param, subscribe, volatile_qos
from lifecycle_msgs.msg import TransitionEvent
from sensor_msgs.msg import Image, PointCloud2
from std_srvs.srv import Trigger
from visualization_msgs.msg import Marker, MarkerArray

MSG_CLASSES = {'itrs_msgs/msg/VoxelGrid': VoxelGrid, 'itrs_msgs/msg/Features': Features,
               'itrs_msgs/msg/Decision': Decision, 'itrs_msgs/msg/Outcome': Outcome,
               'sensor_msgs/msg/PointCloud2': PointCloud2, 'sensor_msgs/msg/Image': Image,
               'visualization_msgs/msg/Marker': Marker,
               'visualization_msgs/msg/MarkerArray': MarkerArray,
               'diagnostic_msgs/msg/DiagnosticArray': DiagnosticArray,
               'lifecycle_msgs/msg/TransitionEvent': TransitionEvent}
# Decisions and outcomes are events; /diagnostics and the transition events are volatile,
# as diagnostic_updater and rcl_lifecycle publish them; every other recorded topic holds
# the graph's current state and is published latched.
EVENTS = frozenset({'/decision/action', '/itrs/outcomes'})
VOLATILE = frozenset({'/diagnostics', *(t for t in TOPICS if t.endswith('/transition_event'))})

PARAMS = [
    Param('bag_path', '', 'bag directory to create (empty: runs/episode_<time>)'),
    Param('storage', 'mcap', f'bag storage: one of {", ".join(STORAGES)}'),
    Param('topics', list(TOPICS), "topics to record (of the graph's itrs_msgs and visual topics)"),
    Param('simulators', [], "namespaces of a pool's further simulators (/sim_1 ...): their "
                            'lifecycle transition events are recorded too'),
    Param('checkpoint_period', 1.0, 's between checkpoints, each putting what was recorded '
                                    'on disk so that a crash loses at most this much '
                                    '(itrs_cli recover-bag); 0: only when the bag closes',
          0.0, 3600.0),
]
TRANSITION_EVENT = 'lifecycle_msgs/msg/TransitionEvent'
# At most this much is held between configure and activate (the oldest goes first).
HELD_BYTES = 64 * 2**20


class RecorderNode(ManagedNode):
    """
    Raw subscriptions to the recorded topics, written to one bag per configure.

    A managed node: configure opens a new bag (``bag_path``; empty: a new timestamped
    one) and subscribes; activate records; deactivate pauses the recording (messages are
    dropped until activate); cleanup closes the bag (metadata.yaml), so the next
    configure can record the next episode into a new bag without a restart.

    What arrives between configure and the first activate is held and written at
    activate: the latched topics' histories come as soon as the new subscriptions
    match, which is often before a lifecycle manager or a user sends activate.
    """

    role = 'recorder'
    holds_back = 'messages are not recorded'

    def __init__(self):
        super().__init__('episode_recorder', PARAMS)
        self.writer: BagWriter | None = None
        self._failure_said = False
        # each topic's offered QoS, asked of the graph at its first message of a configure
        self._offered: dict[str, list] = {}
        # (topic, type, stamp, cdr) received since configure, before activate
        self._held: deque[tuple] | None = None
        self._held_bytes = 0
        self._subscriptions_made: dict = {}          # topic -> subscription
        self._checkpoints = None
        self.create_service(Trigger, 'recorder/status', self.on_status)
        self.create_service(Trigger, 'recorder/stop', self.on_stop)
        self.autostart()

    def configure(self) -> None:
        unknown = [t for t in self.params['topics'] if t not in TOPICS]
        if unknown:
            raise ValueError(f'cannot record {unknown}: known topics are {list(TOPICS)}')
        pool = [str(ns) for ns in self.params['simulators']]
        bad = [ns for ns in pool if not ns.startswith('/') or ns.rstrip('/') == '']
        if bad:
            raise ValueError(f'simulators must be namespaces such as /sim_1, got {bad}')
        self.types = {t: TOPICS[t] for t in self.params['topics']}
        self.types.update({f"{ns.rstrip('/')}/simulator/transition_event": TRANSITION_EVENT
                           for ns in pool})
        path = self.params['bag_path'] or f"runs/episode_{time.strftime('%Y%m%d_%H%M%S')}"
        self.writer = BagWriter(path, self.params['storage'])
        self._failure_said = False
        self._offered = {}
        self._held, self._held_bytes = deque(), 0
        for topic, msgtype in self.types.items():
            if topic in EVENTS:
                qos = event_qos()
            elif topic in VOLATILE or msgtype == TRANSITION_EVENT:
                qos = volatile_qos()
            else:
                qos = latched_qos()
            self._subscriptions_made[topic] = subscribe(
                self, MSG_CLASSES[msgtype], topic,
                lambda raw, t=topic, m=msgtype: self.on_message(t, m, raw), qos, raw=True)
        if self.params['checkpoint_period'] > 0:
            self._checkpoints = self.create_timer(float(self.params['checkpoint_period']),
                                                  self._checkpoint)

    def release(self) -> None:
        """Unsubscribe and close the bag (its metadata.yaml is written now)."""
        self._held = None
        for sub in self._subscriptions_made.values():
            self.destroy_subscription(sub)
        self._subscriptions_made = {}
        if self._checkpoints is not None:
            self.destroy_timer(self._checkpoints)
            self._checkpoints = None
        if self.writer is not None and not self.writer.closed:
            self._close_bag()

    def on_activate(self, state):
        result = super().on_activate(state)
        held, self._held = self._held or (), None
        for message in held:
            self._write(*message)
        self.get_logger().info(f'ready: recording {list(self.types)} to {self.writer.path} '
                               f"({self.params['storage']})"
                               + (f'; {len(held)} held since configure' if held else ''))
        return result

    def on_message(self, topic: str, msgtype: str, raw: bytes) -> None:
        if not self.active and self._held is None:
            return                                   # paused (deactivated): not recorded
        if topic not in self._offered:               # the graph is asked once per topic
            self._offered[topic] = [info.qos_profile
                                    for info in self.get_publishers_info_by_topic(topic)]
        stamp = self.get_clock().now().nanoseconds
        if self.active:
            self._write(topic, msgtype, stamp, raw)
        else:                                        # configured, not yet activated
            self._held.append((topic, msgtype, stamp, bytes(raw)))
            self._held_bytes += len(raw)
            while self._held_bytes > HELD_BYTES and self._held:
                self._held_bytes -= len(self._held.popleft()[3])

    def _write(self, topic, msgtype, stamp, raw) -> None:
        first = not self.writer.counts.get(topic)
        self.writer.write(topic, msgtype, stamp, raw, offered_qos=self._offered[topic])
        if first and self.writer.counts.get(topic):
            self.get_logger().info(f'first message on {topic}')
        self._say_failure()

    def _checkpoint(self) -> None:
        self.writer.checkpoint()
        self._say_failure()

    def _say_failure(self) -> None:
        if self.writer.failed and not self._failure_said:
            self._failure_said = True
            self.get_logger().error(
                f'recording stopped: {self.writer.failed}; what the last checkpoint put on '
                f'disk is kept (itrs_cli recover-bag {self.writer.path}); the node stays up')

    def _summary(self) -> str:
        writer = self.writer
        return json.dumps({'bag': str(Path(writer.path).resolve()) if writer else None,
                           'counts': writer.counts if writer else {},
                           'closed': writer.closed if writer else True,
                           'failed': writer.failed if writer else None,
                           'state': self.lifecycle_label,
                           # publishers matched, as DDS reports them: a caller can wait
                           # until a volatile topic (transition events) reaches the bag
                           'matched': {topic: sub.get_publisher_count()
                                       for topic, sub in self._subscriptions_made.items()}})

    def on_status(self, request, response):
        response.success = self.writer is None or self.writer.failed is None
        response.message = self._summary()
        return response

    def on_stop(self, request, response):
        if self.writer is None:
            response.success = False
            response.message = f'no bag is open: the recorder is {self.lifecycle_label}'
            return response
        response.message = self._close_bag()
        response.success = self.writer.failed is None
        return response

    def _close_bag(self) -> str:
        """Close the bag (metadata.yaml), say so and how it went; return the summary."""
        self.writer.close()
        self._say_failure()
        summary = self._summary()
        self.get_logger().info(f'bag closed: {summary}')
        return summary


def main(argv=None) -> int:
    return run_node(RecorderNode, prog='episode_recorder', argv=argv,
                    description='Episode recorder: itrs_msgs topics -> rosbag2 bag (rosbags).',
                    parameters=[p.help_row() for p in [*PARAMS, AUTOSTART]])
