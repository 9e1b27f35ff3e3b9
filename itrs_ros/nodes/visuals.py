"""
Standard ROS messages of the visual topics (RViz, Foxglove), from ``visual_geometry``.

The graph's own types (``itrs_msgs``) carry what the nodes need; these carry the same
states in types every viewer draws. The README's graph table lists the topics.
"""

from __future__ import annotations

import threading
from typing import Callable, Hashable, Sequence

from itrs_ros.nodes.ros_common import advertise
from itrs_ros.nodes.visual_geometry import Shape
import numpy as np
from rclpy.event_handler import PublisherEventCallbacks
from sensor_msgs.msg import Image, PointCloud2, PointField
from visualization_msgs.msg import Marker, MarkerArray

_KINDS = {'cube': Marker.CUBE, 'sphere': Marker.SPHERE, 'text': Marker.TEXT_VIEW_FACING}


def point_cloud(points: np.ndarray, header) -> PointCloud2:
    """Return an (N, 3) float32 array as an unordered x, y, z PointCloud2."""
    pts = np.ascontiguousarray(points, dtype=np.float32).reshape(-1, 3)
    msg = PointCloud2()
    msg.header = header
    msg.height = 1
    msg.width = int(pts.shape[0])
    msg.fields = [PointField(name=n, offset=4 * i, datatype=PointField.FLOAT32, count=1)
                  for i, n in enumerate('xyz')]
    msg.is_bigendian = False
    msg.point_step = 12
    msg.row_step = 12 * msg.width
    msg.is_dense = True
    msg.data = pts.tobytes()          # bytes: the fast path of a uint8[] field
    return msg


def depth_image(pixels: np.ndarray, header) -> Image:
    """Return a (rows, cols) float32 array as a 32FC1 Image."""
    img = np.ascontiguousarray(pixels, dtype=np.float32)
    msg = Image()
    msg.header = header
    msg.height, msg.width = (int(v) for v in img.shape)
    msg.encoding = '32FC1'
    msg.is_bigendian = 0
    msg.step = 4 * msg.width
    msg.data = img.tobytes()
    return msg


def marker(shape: Shape, header, ns: str, marker_id: int) -> Marker:
    """Return one Shape as a Marker (ADD), in ``header``'s frame."""
    msg = Marker()
    msg.header = header
    msg.ns = ns
    msg.id = int(marker_id)
    msg.type = _KINDS[shape.kind]
    msg.action = Marker.ADD
    msg.pose.position.x, msg.pose.position.y, msg.pose.position.z = shape.centre
    (msg.pose.orientation.x, msg.pose.orientation.y, msg.pose.orientation.z,
     msg.pose.orientation.w) = shape.orientation
    msg.scale.x, msg.scale.y, msg.scale.z = (max(float(v), 1e-3) for v in shape.size)
    msg.color.r, msg.color.g, msg.color.b, msg.color.a = shape.colour
    msg.text = shape.text
    return msg


def marker_array(shapes: Sequence[Shape], header, ns: str) -> MarkerArray:
    """Return the Shapes of one state, after a DELETEALL that clears the state before."""
    clear = Marker()
    clear.header = header
    clear.ns = ns
    clear.action = Marker.DELETEALL
    markers = [marker(s, header, ns, s.shape_id if s.shape_id >= 0 else i)
               for i, s in enumerate(shapes)]
    return MarkerArray(markers=[clear, *markers])


class VisualTopic:
    """
    A publisher whose messages are built only while someone listens.

    ``offer`` hands over how to build the current state's message; it is built and
    published at once if the topic has a subscriber, else not at all. A subscriber
    that comes later (Foxglove opened, the recorder started after the node) is sent
    the current state's message when it matches, once.
    """

    def __init__(self, node, msg_type, topic: str, qos):
        self._lock = threading.Lock()
        self._current: tuple[Hashable, Callable[[], object]] | None = None
        self._sent: Hashable = None
        callbacks = PublisherEventCallbacks(matched=self._on_matched)
        self.publisher = advertise(node, msg_type, topic, qos, event_callbacks=callbacks)

    def offer(self, key: Hashable, build: Callable[[], object]) -> None:
        """Make ``build`` the current state's message (``key``: the state's identity)."""
        with self._lock:
            self._current = (key, build)
            if self.publisher.get_subscription_count() > 0:
                self._send()

    def _send(self) -> None:
        key, build = self._current
        if key != self._sent:
            self.publisher.publish(build())
            self._sent = key

    def _on_matched(self, status) -> None:
        if status.current_count_change > 0:
            with self._lock:
                if self._current is not None:
                    self._send()
