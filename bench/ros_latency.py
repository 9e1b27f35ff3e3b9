"""
ROS 2 latency of the node graph.

Targets: Simulate p50 <= 2 ms, Features -> Decision p50 <= 1 ms.

Separate processes over real DDS (discovery on localhost, a domain of its own):
  * a simulator node serving a replay backend that publishes a 64^3 VoxelGrid per
    committed state (the grid in the loop),
  * a decision node with a policy (thermometer binariser + tree) fitted on the table,
  * this process as the client.
Measured: Simulate trial round trips, commit round trips (each publishes a grid), the
time until the committed state's grid arrives, and Features -> Decision both inside
the decision node (Decision.latency_ms) and end to end through DDS.

  python -m bench.ros_latency [--calls 500] [--grid 64]

``--visuals`` measures instead what the visual topics (PointCloud2, boxes
MarkerArray, depth Image, EHCPBU Marker, decision MarkerArray) add to the
grid-to-decision path (the target: at most 10 ms p50 per committed state at 300
boxes): the PyBullet trailer, perception and decision nodes; each state is a new
trailer (Reset), and its latency runs from the grid's stamp to this process
receiving the Decision. Rounds with and without
subscribers to the visual topics alternate, so both see the same machine load.

  python -m bench.ros_latency --visuals [--boxes 300] [--states 40]
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path
import signal
import subprocess
import sys
import tempfile
import time

from bench.ros_env import localhost_ros
import numpy as np

ROOT = Path(__file__).resolve().parents[1]


class GridReplay:
    """A ReplaySimulator that also has a voxel grid per state (deterministic noise)."""

    def __init__(self, replay, size: int):
        self._replay = replay
        self._size = size

    def __getattr__(self, name):
        return getattr(self._replay, name)

    def voxel_grid(self, state_id=None):
        sid = self._replay.state_id if state_id is None else state_id
        rng = np.random.default_rng(sid)
        occ = rng.integers(0, 3, size=(self._size,) * 3, dtype=np.uint8)
        return occ, 0.05, np.zeros(3)


def serve(store_path: str, size: int) -> int:
    from itrs_ros.nodes.node_main import run_node
    from itrs_ros.core.store import Store
    from itrs_ros.nodes.simulator_node import SimulatorNode
    from sim_bridge.replay import OracleTable, ReplaySimulator

    backend = GridReplay(ReplaySimulator(OracleTable.from_store(Store(store_path))), size)
    return run_node(lambda: SimulatorNode(backend=backend), prog='bench_simulator',
                    description='bench',
                    argv=[sys.argv[0], '--ros-args', '-r', '__node:=bench_simulator'])


def _bench_node(name: str):
    """Start rclpy with one node; return it, its executor and a bounded spin-until."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    rclpy.init()
    node = rclpy.create_node(name)
    ex = SingleThreadedExecutor()
    ex.add_node(node)

    def spin_until(pred, timeout):
        end = time.monotonic() + timeout
        while not pred():
            if time.monotonic() > end:
                raise TimeoutError('benchmark peer did not answer')
            ex.spin_once(timeout_sec=0.001)

    return node, ex, spin_until


def pct(values, q):
    return float(np.percentile(np.asarray(values) * 1e3, q))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--calls', type=int, default=500)
    parser.add_argument('--grid', type=int, default=64)
    parser.add_argument('--serve', help=argparse.SUPPRESS)
    parser.add_argument('--visuals', action='store_true', help='cost of the visual topics instead')
    parser.add_argument('--boxes', type=int, default=300, help='boxes per trailer (--visuals)')
    parser.add_argument('--states', type=int, default=40, help='states per mode (--visuals)')
    args = parser.parse_args()
    if args.serve:
        return serve(args.serve, args.grid)
    if args.visuals:
        return visuals_bench(args.boxes, args.states)

    import rclpy

    from itrs_msgs.msg import Decision, Features, VoxelGrid
    from itrs_msgs.srv import Simulate
    from itrs_ros.core.binarisers import ThermometerBinariser
    from itrs_ros.core.policy import Policy
    from itrs_ros.nodes.ros_common import event_qos, latched_qos
    from itrs_ros.core.store import Store
    from itrs_ros.core.tree import fit
    from sim_bridge.random_table import random_oracle_table

    localhost_ros(87)
    tmp = Path(tempfile.mkdtemp(prefix='ros_latency_'))
    length = max(3, args.calls // 10 + 2)
    table = random_oracle_table(n_episodes=12, length=length, n_actions=2, dim=65, seed=3)
    with Store(tmp / 'table.sqlite') as store:
        table.to_store(store)
    rows = ~np.isnan(table.reward).any(axis=1)
    binariser = ThermometerBinariser(levels=2).fit(table.features[rows])
    tree = fit(binariser.encode(table.features[rows]), table.reward[rows], lam=0.001, max_depth=3)
    Policy(tree, binariser, table.action_names, t=int(rows.sum()), epsilon=0.45, delta=0.45
           ).save_atomic(tmp / 'policy.json')

    env = dict(os.environ)
    procs = [
        subprocess.Popen([sys.executable, __file__, '--serve', str(tmp / 'table.sqlite'),
                          '--grid', str(args.grid)], env=env, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL, start_new_session=True),
        subprocess.Popen(['decision', '--ros-args', '-p', f'policy_path:={tmp / "policy.json"}',
                          '-p', 'features_topic:=bench/features'], env=env,
                         stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL, start_new_session=True),
    ]
    node, ex, spin_until = _bench_node('ros_latency_bench')

    try:
        client = node.create_client(Simulate, 'sim/simulate')
        grids, decisions = [], []
        node.create_subscription(VoxelGrid, 'sim/voxel_grid',
                                 lambda m: grids.append((time.perf_counter(), m.state_id)),
                                 latched_qos())
        dsub = node.create_subscription(Decision, 'decision/action',
                                        lambda m: decisions.append((time.perf_counter(), m)),
                                        event_qos())
        fpub = node.create_publisher(Features, 'bench/features', latched_qos())
        spin_until(client.service_is_ready, 60)
        spin_until(lambda: bool(grids), 60)
        spin_until(lambda: dsub.get_publisher_count() > 0, 60)

        def call(request):
            t0 = time.perf_counter()
            future = client.call_async(request)
            spin_until(future.done, 30)
            return time.perf_counter() - t0, future.result()

        state = grids[-1][1]
        for _ in range(20):   # warm-up
            call(Simulate.Request(state_id=state, action=0))
        trial = [call(Simulate.Request(state_id=state, action=i % 2))[0]
                 for i in range(args.calls)]

        commits, grid_lat = [], []
        n_commit = min(args.calls // 5, length - 3)
        for _ in range(n_commit):
            t_send = time.perf_counter()
            dt, answer = call(Simulate.Request(state_id=state, action=int(table.committed_action[
                table.state_ids.tolist().index(state)]), commit=True))
            commits.append(dt)
            state = answer.next_state_id
            spin_until(lambda: grids[-1][1] == state, 30)
            grid_lat.append(grids[-1][0] - t_send)

        in_node, e2e = [], []
        for i in range(args.calls):
            msg = Features()
            msg.state_id = 10_000_000 + i
            msg.vector = table.features[i % len(table.features)].tolist()
            t0 = time.perf_counter()
            fpub.publish(msg)
            spin_until(lambda: decisions and decisions[-1][1].state_id == msg.state_id, 30)
            e2e.append(decisions[-1][0] - t0)
            in_node.append(decisions[-1][1].latency_ms / 1e3)
    finally:
        ex.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=10)
            except subprocess.TimeoutExpired:
                p.kill()

    print(f'# bench/ros_latency.py --calls {args.calls} --grid {args.grid}  (replay backend, '
          f'{args.grid}^3 VoxelGrid = {args.grid ** 3} bytes per committed state, '
          'separate processes, '
          f'Fast DDS on localhost)')
    print(f'{"measure":46s} {"n":>5s} {"p50 ms":>8s} {"p95 ms":>8s}')
    rows_out = [('Simulate round trip, trial (commit=false)', trial),
                ('Simulate round trip, commit (+ grid publish)', commits),
                ('commit request -> its grid received', grid_lat),
                ('Features -> Decision inside the node', in_node),
                ('Features -> Decision end to end (DDS)', e2e)]
    for name, values in rows_out:
        print(f'{name:46s} {len(values):5d} {pct(values, 50):8.3f} {pct(values, 95):8.3f}')
    return 0


VISUAL_TOPICS = {'sim/occupied_voxels': 'PointCloud2', 'sim/boxes': 'MarkerArray',
                 'perception/depth_image': 'Image', 'perception/ehcpbu_prism': 'Marker',
                 'decision/markers': 'MarkerArray'}


def _trailer_policy(path: Path) -> None:
    from itrs_ros.core.binarisers import ThermometerBinariser
    from itrs_ros.core.policy import Policy
    from itrs_ros.core.tree import fit

    rng = np.random.default_rng(0)
    X = rng.random((200, 65)).astype(np.float32)
    R = np.stack([X[:, 0], 1.0 - X[:, 0]], axis=1)
    binariser = ThermometerBinariser(levels=2).fit(X)
    tree = fit(binariser.encode(X), R, lam=0.001, max_depth=2)
    Policy(tree, binariser, ('pick', 'sweep'), t=200, epsilon=0.45, delta=0.45).save_atomic(path)


def visuals_bench(boxes: int, states: int) -> int:
    import rclpy
    from sensor_msgs.msg import Image, PointCloud2
    from visualization_msgs.msg import Marker, MarkerArray

    from itrs_msgs.msg import Decision
    from itrs_msgs.srv import Reset
    from itrs_ros.nodes.ros_common import event_qos, latched_qos

    classes = {'PointCloud2': PointCloud2, 'Image': Image, 'Marker': Marker,
               'MarkerArray': MarkerArray}
    localhost_ros(88)
    tmp = Path(tempfile.mkdtemp(prefix='ros_visuals_'))
    _trailer_policy(tmp / 'policy.json')
    env = dict(os.environ)
    commands = [['simulator', '--ros-args', '-p', 'backend:=trailer', '-p', f'n_boxes:={boxes}'],
                ['perception'],
                ['decision', '--ros-args', '-p', f'policy_path:={tmp / "policy.json"}']]
    procs = [subprocess.Popen(c, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                              start_new_session=True) for c in commands]
    node, ex, spin_until = _bench_node('ros_visuals_bench')

    latency = {False: [], True: []}
    received = dict.fromkeys(VISUAL_TOPICS, 0)
    try:
        decided: dict[int, tuple[float, object]] = {}
        dsub = node.create_subscription(Decision, 'decision/action',
                                        lambda m: decided.setdefault(m.state_id, (time.time(), m)),
                                        event_qos())
        reset = node.create_client(Reset, 'sim/reset')
        spin_until(reset.service_is_ready, 120)
        spin_until(lambda: dsub.get_publisher_count() > 0, 60)
        seed = 100
        for round_ in range(2 * states):
            with_visuals = round_ % 2 == 1
            subs = []
            if with_visuals:
                for topic, kind in VISUAL_TOPICS.items():
                    subs.append(node.create_subscription(
                        classes[kind], topic,
                        lambda _raw, t=topic: received.__setitem__(t, received[t] + 1),
                        latched_qos(), raw=True))
                spin_until(lambda: all(s.get_publisher_count() > 0 for s in subs), 30)
                before = dict(received)
            seed += 1
            future = reset.call_async(Reset.Request(seed=seed))
            spin_until(future.done, 120)
            sid = future.result().state_id
            spin_until(lambda: sid in decided, 60)
            t_recv, msg = decided[sid]
            stamp = msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9
            if round_ >= 2:                         # the first of each mode warms up
                latency[with_visuals].append(t_recv - stamp)
            if with_visuals:
                spin_until(lambda: all(received[t] > before[t] for t in VISUAL_TOPICS), 30)
                for sub in subs:
                    node.destroy_subscription(sub)
    finally:
        ex.shutdown()
        node.destroy_node()
        rclpy.try_shutdown()
        for p in procs:
            p.send_signal(signal.SIGINT)
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()

    off, on = latency[False], latency[True]
    print(f'# bench/ros_latency.py --visuals --boxes {boxes} --states {states}  '
          '(PyBullet trailer, '
          f'perception and decision nodes, separate processes, Fast DDS on localhost)')
    print(f'{"grid stamp -> Decision received":40s} {"n":>5s} {"p50 ms":>8s} {"p95 ms":>8s}')
    print(f'{"  no visual subscriber":40s} {len(off):5d} {pct(off, 50):8.3f} {pct(off, 95):8.3f}')
    print(f'{"  every visual topic subscribed":40s} {len(on):5d} {pct(on, 50):8.3f} '
          f'{pct(on, 95):8.3f}')
    print(f'{"added by the visual topics (p50)":40s} {"":5s} {pct(on, 50) - pct(off, 50):8.3f}')
    print(f'visual messages received: {received}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
