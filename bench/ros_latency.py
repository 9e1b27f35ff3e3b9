"""ROS 2 latency of the node graph (issue #5 targets: Simulate p50 <= 2 ms, Features ->
Decision p50 <= 1 ms).

Separate processes over real DDS (discovery on localhost, a domain of its own):
  * a simulator node serving a replay backend that publishes a 64^3 VoxelGrid per
    committed state (the grid in the loop),
  * a decision node with a policy (thermometer binariser + tree) fitted on the table,
  * this process as the client.
Measured: Simulate trial round trips, commit round trips (each publishes a grid), the
time until the committed state's grid arrives, and Features -> Decision both inside
the decision node (Decision.latency_ms) and end to end through DDS.

  python -m bench.ros_latency [--calls 500] [--grid 64]
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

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
    return run_node(lambda: SimulatorNode(backend=backend), prog='bench_simulator', description='bench',
                    argv=[sys.argv[0], '--ros-args', '-r', '__node:=bench_simulator'])


def pct(values, q):
    return float(np.percentile(np.asarray(values) * 1e3, q))


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--calls', type=int, default=500)
    parser.add_argument('--grid', type=int, default=64)
    parser.add_argument('--serve', help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.serve:
        return serve(args.serve, args.grid)

    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from itrs_msgs.msg import Decision, Features, VoxelGrid
    from itrs_msgs.srv import Simulate
    from itrs_ros.core.binarisers import ThermometerBinariser
    from itrs_ros.core.policy import Policy
    from itrs_ros.nodes.ros_common import event_qos, latched_qos
    from itrs_ros.core.store import Store
    from itrs_ros.core.tree import fit
    from sim_bridge.random_table import random_oracle_table

    os.environ.setdefault('ROS_DOMAIN_ID', '87')
    os.environ['ROS_AUTOMATIC_DISCOVERY_RANGE'] = os.environ.get('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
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
        subprocess.Popen([sys.executable, __file__, '--serve', str(tmp / 'table.sqlite'), '--grid', str(args.grid)],
                         env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True),
        subprocess.Popen(['decision', '--ros-args', '-p', f'policy_path:={tmp / "policy.json"}',
                          '-p', 'features_topic:=bench/features'], env=env, stdout=subprocess.DEVNULL,
                         stderr=subprocess.DEVNULL, start_new_session=True),
    ]
    rclpy.init()
    node = rclpy.create_node('ros_latency_bench')
    ex = SingleThreadedExecutor()
    ex.add_node(node)

    def spin_until(pred, timeout):
        end = time.monotonic() + timeout
        while not pred():
            if time.monotonic() > end:
                raise TimeoutError('benchmark peer did not answer')
            ex.spin_once(timeout_sec=0.001)

    try:
        client = node.create_client(Simulate, 'sim/simulate')
        grids, decisions = [], []
        node.create_subscription(VoxelGrid, 'sim/voxel_grid', lambda m: grids.append((time.perf_counter(), m.state_id)),
                                 latched_qos())
        dsub = node.create_subscription(Decision, 'decision/action',
                                        lambda m: decisions.append((time.perf_counter(), m)), event_qos())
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
        trial = [call(Simulate.Request(state_id=state, action=i % 2))[0] for i in range(args.calls)]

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
          f'{args.grid}^3 VoxelGrid = {args.grid ** 3} bytes per committed state, separate processes, '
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


if __name__ == '__main__':
    sys.exit(main())
