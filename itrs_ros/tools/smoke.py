"""
A cross-process smoke check of the ROS 2 stack and the built itrs_msgs.

``smoke_server`` publishes one deterministic 64x64x64 VoxelGrid (reliable,
transient-local) and serves ``Simulate`` with a fixed, recognisable answer;
``smoke_client`` checks that the grid arrives intact (SHA-256 of its data against the
same deterministic content) and that ``Simulate`` answers. The main job runs the pair
before anything else so that a broken middleware shows up in seconds, not after a
training run.
"""

from __future__ import annotations

import hashlib
import json
import sys
import time

import numpy as np

SIZE = 64
SMOKE_REWARD = 0.25


def smoke_grid_bytes(seed: int, size: int = SIZE) -> bytes:
    """Deterministic voxel content: FREE/OCCUPIED/UNKNOWN values from ``seed``."""
    rng = np.random.default_rng(seed)
    return rng.integers(0, 3, size=size ** 3, dtype=np.uint8).tobytes()


def _make_server():
    from rclpy.node import Node

    from itrs_msgs.msg import VoxelGrid
    from itrs_msgs.srv import Simulate
    from itrs_ros.nodes.ros_common import latched_qos

    class SmokeServer(Node):

        def __init__(self):
            super().__init__('smoke_server')
            self.declare_parameter('seed', 7)
            seed = int(self.get_parameter('seed').value)
            self._pub = self.create_publisher(VoxelGrid, 'sim/voxel_grid', latched_qos())
            self._srv = self.create_service(Simulate, 'sim/simulate', self._on_simulate)
            grid = VoxelGrid()
            grid.header.frame_id = 'trailer'
            grid.header.stamp = self.get_clock().now().to_msg()
            grid.state_id = 1
            grid.resolution = 0.05
            grid.size_x = grid.size_y = grid.size_z = SIZE
            grid.encoding = VoxelGrid.ENCODING_OCCUPANCY_U8
            grid.data = smoke_grid_bytes(seed)
            self._pub.publish(grid)
            digest = hashlib.sha256(grid.data).hexdigest()
            self.get_logger().info(f'published {SIZE}^3 grid sha256={digest}')
            print(json.dumps({'ready': True, 'sha256': digest}), flush=True)

        def _on_simulate(self, request, response):
            response.success = request.state_id == 1
            response.message = 'ok' if response.success else f'unknown state_id {request.state_id}'
            response.reward = SMOKE_REWARD if response.success else 0.0
            response.next_state_id = 2 if request.commit else 1
            response.action_name = f'action_{request.action}'
            return response

    return SmokeServer()


def server_main(argv=None) -> int:
    from itrs_ros.nodes.node_main import run_node
    return run_node(_make_server, prog='smoke_server', argv=argv,
                    description='Publish a deterministic 64^3 VoxelGrid and serve Simulate '
                                '(smoke check).',
                    parameters=[('seed', 7, 'seed of the grid content')])


def run_client(seed: int, timeout: float) -> dict:
    """Receive the grid, verify it, call Simulate; return a result dictionary."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from itrs_msgs.msg import VoxelGrid
    from itrs_msgs.srv import Simulate
    from itrs_ros.nodes.ros_common import latched_qos

    node = rclpy.create_node('smoke_client')
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    received = []
    node.create_subscription(VoxelGrid, 'sim/voxel_grid', received.append, latched_qos())
    client = node.create_client(Simulate, 'sim/simulate')
    deadline = time.monotonic() + timeout
    result = {'grid_ok': False, 'simulate_ok': False}
    try:
        while not received and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        if not received:
            result['error'] = f'no VoxelGrid within {timeout} s'
            return result
        grid = received[0]
        expected = hashlib.sha256(smoke_grid_bytes(seed)).hexdigest()
        got = hashlib.sha256(bytes(grid.data)).hexdigest()
        result.update(sha256=got,
                      grid_ok=(got == expected
                               and grid.size_x * grid.size_y * grid.size_z == len(grid.data)))
        while not client.service_is_ready() and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        request = Simulate.Request(state_id=grid.state_id, action=0, commit=False)
        t0 = time.monotonic()
        future = client.call_async(request)
        while not future.done() and time.monotonic() < deadline:
            executor.spin_once(timeout_sec=0.05)
        if not future.done():
            result['error'] = f'no Simulate answer within {timeout} s'
            return result
        answer = future.result()
        result.update(
            simulate_ok=bool(answer.success and abs(answer.reward - SMOKE_REWARD) < 1e-6),
            simulate_ms=round((time.monotonic() - t0) * 1e3, 3))
        return result
    finally:
        executor.shutdown()
        node.destroy_node()


def client_main(argv=None) -> int:
    import rclpy

    from itrs_ros.nodes.node_main import parse_cli
    argv = list(sys.argv if argv is None else argv)
    parse_cli('smoke_client',
              'Check the smoke_server grid and Simulate answer; exit 1 on failure.',
              [('seed', 7, 'seed the server used'), ('timeout', 20.0, 'seconds to wait')], argv)
    rclpy.init(args=argv)
    try:
        probe = rclpy.create_node('smoke_client_params')
        probe.declare_parameter('seed', 7)
        probe.declare_parameter('timeout', 20.0)
        seed = int(probe.get_parameter('seed').value)
        timeout = float(probe.get_parameter('timeout').value)
        probe.destroy_node()
        result = run_client(seed, timeout)
    finally:
        rclpy.try_shutdown()
    print(json.dumps(result), flush=True)
    return 0 if result['grid_ok'] and result['simulate_ok'] else 1
