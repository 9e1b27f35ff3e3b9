"""
The perception node: VoxelGrid -> Features (the paper's map Phi).

Subscribes ``sim/voxel_grid`` and publishes ``perception/features``, both reliable and
transient-local. A grid that fails validation (encoding, length vs sizes here; voxel
values, resolution, origin in ``perception.validate_grid``) is rejected with a logged
error and never half-processed.

For RViz and Foxglove, and only while someone subscribes, it also publishes the 8 x 8
depth map as a ``sensor_msgs/Image`` (32FC1, row 0 at the top) on
``perception/depth_image`` and the EHCPBU prism behind the pick point as a
``visualization_msgs/Marker`` on ``perception/ehcpbu_prism``. Once a second
``/diagnostics`` carries its status, ``perception: features``: the grids turned into
features and rejected, the last rejection's reason (WARN until a good grid follows), and
the median time a grid takes.
"""

from __future__ import annotations

# First, so that a stop signal during the imports below ends the process cleanly.
from itrs_ros.nodes import early_stop  # noqa: F401, I202

import time  # noqa: I100  (after early_stop, on purpose)

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from itrs_msgs.msg import Features, VoxelGrid
from itrs_ros.core import perception
from itrs_ros.core.grid_check import grid_array
from itrs_ros.nodes import visuals
from itrs_ros.nodes.node_main import run_node
from itrs_ros.nodes.ros_common import (advertise, declare, diagnostic_array, key_values,
                                       latched_qos, Param, publish_status, RecentTimes,
                                       status_name, subscribe)
from itrs_ros.nodes.visual_geometry import depth_pixels, ehcpbu_prism
import numpy as np
from rclpy.node import Node
from sensor_msgs.msg import Image
from visualization_msgs.msg import Marker

PARAMS = [
    Param('grid_topic', 'sim/voxel_grid', 'input VoxelGrid topic'),
    Param('features_topic', 'perception/features', 'output Features topic'),
]


def features_message(grid: VoxelGrid, occupancy: np.ndarray) -> Features:
    """Return the Features of a validated grid (same header and state id)."""
    origin = (grid.origin.x, grid.origin.y, grid.origin.z)
    pf = perception.features_from_grid(occupancy, grid.resolution, origin)
    msg = Features()
    msg.header = grid.header
    msg.state_id = grid.state_id
    depth = np.asarray(pf.depth, dtype=np.float32)
    msg.depth_rows, msg.depth_cols = (int(v) for v in depth.shape)
    msg.depth = depth.ravel().tolist()
    msg.ehcpbu = float(pf.ehcpbu)
    msg.pick_point.x, msg.pick_point.y, msg.pick_point.z = (float(v) for v in pf.pick_point)
    msg.pick_valid = bool(pf.pick_valid)
    msg.occupied_fraction = float(pf.occupied_fraction)
    msg.vector = np.asarray(perception.feature_vector(pf), dtype=np.float32).tolist()
    return msg


def prism_marker(features: Features) -> Marker:
    """Return the EHCPBU prism of ``features`` as a CUBE marker (DELETE when no pick)."""
    p = features.pick_point
    prism = visuals.marker(ehcpbu_prism((p.x, p.y, p.z)), features.header, 'ehcpbu', 0)
    if not features.pick_valid:
        prism.action = Marker.DELETE      # an empty trailer: no pick, no prism
    return prism


class PerceptionNode(Node):
    """VoxelGrid in, Features (and, for listeners, the visual topics) out."""

    def __init__(self):
        super().__init__('perception')
        self.params = declare(self, PARAMS)
        self.rejected = 0
        self.processed = 0
        self.last_rejection: str | None = None     # cleared by the next good grid
        self.last_state_id: int | None = None
        self.grid_ms = RecentTimes()
        publish_status(self, self.diagnostics)
        self.pub = advertise(self, Features, self.params['features_topic'], latched_qos())
        self.image = visuals.VisualTopic(self, Image, 'perception/depth_image', latched_qos())
        self.prism = visuals.VisualTopic(self, Marker, 'perception/ehcpbu_prism', latched_qos())
        subscribe(self, VoxelGrid, self.params['grid_topic'], self.on_grid, latched_qos())
        self.get_logger().info(
            f"ready: {self.params['grid_topic']} -> {self.params['features_topic']}")

    def on_grid(self, grid: VoxelGrid) -> None:
        t0 = time.perf_counter()
        try:
            occupancy = grid_array(grid.encoding, (grid.size_x, grid.size_y, grid.size_z),
                                   grid.data)
            msg = features_message(grid, occupancy)
        except ValueError as exc:
            self.rejected += 1
            self.last_rejection = f'rejected VoxelGrid of state {grid.state_id}: {exc}'
            self.get_logger().error(self.last_rejection)
            return
        self.pub.publish(msg)
        self.processed += 1
        self.last_rejection, self.last_state_id = None, int(grid.state_id)
        self.publish_visuals(msg)
        ms = (time.perf_counter() - t0) * 1e3
        self.grid_ms.add(ms)
        self.get_logger().debug(f'state {grid.state_id}: features in {ms:.1f} ms')

    def diagnostics(self) -> DiagnosticArray:
        """Return the node's status: grids turned into features and rejected."""
        rejection = self.last_rejection
        if rejection is not None:
            level, text = DiagnosticStatus.WARN, rejection
        elif self.processed == 0:
            level, text = DiagnosticStatus.OK, f"waiting for {self.params['grid_topic']}"
        else:
            level, text = DiagnosticStatus.OK, 'processing'
        return diagnostic_array(self, [DiagnosticStatus(
            level=level, name=status_name(self, 'features'), message=text, values=key_values(
                processed=self.processed, rejected=self.rejected,
                last_state_id='none' if self.last_state_id is None else self.last_state_id,
                grid_ms_median=self.grid_ms.median()))])

    def publish_visuals(self, features: Features) -> None:
        """Offer the depth image and the EHCPBU prism of ``features`` to their listeners."""
        key = (features.state_id, features.header.stamp.sec, features.header.stamp.nanosec)
        self.image.offer(key, lambda: visuals.depth_image(
            depth_pixels(features.depth, features.depth_rows, features.depth_cols),
            features.header))
        self.prism.offer(key, lambda: prism_marker(features))


def main(argv=None) -> int:
    return run_node(PerceptionNode, prog='perception', argv=argv,
                    description='Perception node: VoxelGrid -> depth map, EHCPBU and pick point.',
                    parameters=[p.help_row() for p in PARAMS])
