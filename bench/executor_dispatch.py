"""
What the executor costs a node that waits on Simulate answers inside a callback.

The trainer and the decision node block in a callback (TrainStep, run_episode) while
the answers they wait for are taken by the executor's other threads. This measures that
pattern with rclpy's MultiThreadedExecutor and with ``DispatchExecutor``: a synthetic
simulator process, and in this process a node whose one callback makes ``--steps``
steps of the trainer's calls through ``RosSimulator`` (every action of the state tried,
then one committed, which publishes the next state's Features). Printed per executor:
the wall time of the steps, each call's round trip (p50, p95, max), the CPU time this
process used meanwhile, and how many handlers the executor handed to its thread pool.

  python -m bench.executor_dispatch [--steps 30] [--rounds 3]
"""

from __future__ import annotations

import argparse
import sys
import threading
import time

from bench.ros_env import synthetic_simulator
import numpy as np


def measure(executor_factory, steps: int, timeout: float = 120.0,
            domain_id: int | None = None) -> dict:
    """Run ``steps`` trainer steps in a callback of a node spun by ``executor_factory(ctx)``."""
    import rclpy
    from rclpy.context import Context

    from itrs_ros.nodes.ros_common import stop_spinning
    from itrs_ros.nodes.simulator_client import RosSimulator

    context = Context()
    rclpy.init(context=context, domain_id=domain_id,
               signal_handler_options=rclpy.SignalHandlerOptions.NO)
    node = rclpy.create_node('executor_dispatch_bench', context=context)
    executor = executor_factory(context)
    pool_submit = executor._executor.submit
    submissions = [0]

    def counted(*args, **kwargs):
        submissions[0] += 1
        return pool_submit(*args, **kwargs)

    executor._executor.submit = counted
    sim = RosSimulator(node, None, features_topic='sim/features', timeout=20.0, retries=0)
    result: dict = {}
    finished = threading.Event()

    def work():
        timer.cancel()
        try:
            state = sim.reset(0)
            n = len(sim.action_names)
            calls, t0, cpu0, sub0 = [], time.monotonic(), time.process_time(), submissions[0]
            for _ in range(steps):
                for action in range(n):
                    c0 = time.monotonic()
                    sim.simulate(state, action)
                    calls.append(time.monotonic() - c0)
                c0 = time.monotonic()
                state = sim.simulate(state, 0, commit=True).next_state_id
                calls.append(time.monotonic() - c0)
            result.update(wall=time.monotonic() - t0, cpu=time.process_time() - cpu0,
                          submissions=submissions[0] - sub0, calls=np.asarray(calls))
        except Exception as exc:       # reported by the caller
            result['error'] = exc
        finally:
            finished.set()

    timer = node.create_timer(0.5, work)
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    try:
        if not finished.wait(timeout):
            raise TimeoutError(f'{steps} steps did not finish within {timeout} s')
    finally:
        stop_spinning(executor, spinner, timeout=5.0)     # before the node goes
        node.destroy_node()
        rclpy.shutdown(context=context)
    if 'error' in result:
        raise result['error']
    return result


def executors() -> dict:
    from rclpy.executors import MultiThreadedExecutor

    from itrs_ros.nodes.dispatch_executor import DispatchExecutor
    return {'rclpy MultiThreadedExecutor': lambda c: MultiThreadedExecutor(4, context=c),
            'DispatchExecutor': lambda c: DispatchExecutor(4, context=c)}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument('--steps', type=int, default=30)
    ap.add_argument('--rounds', type=int, default=3, help='alternating runs per executor')
    args = ap.parse_args(argv)
    rows = []
    with synthetic_simulator('89') as domain:
        print(f'steps={args.steps} rounds={args.rounds} domain={domain} '
              f'(synthetic simulator, 3 actions: 3 trials + 1 commit a step)')
        # no wait for the simulator here: the first Reset waits for its service
        for r in range(args.rounds):
            for name, factory in executors().items():
                m = measure(factory, args.steps)
                ms = m['calls'] * 1e3
                rows.append((name, r, m['wall'], np.percentile(ms, 50), np.percentile(ms, 95),
                             ms.max(), m['cpu'], m['submissions'], len(ms)))
                print(f'  round {r} {name}: {m["wall"]:.2f} s', file=sys.stderr, flush=True)
    print('| executor | round | wall s | call p50 ms | p95 ms | max ms | CPU s | handlers '
          'submitted | calls |')
    print('|---|---|---|---|---|---|---|---|---|')
    for name, r, wall, p50, p95, mx, cpu, subs, n in rows:
        print(f'| {name} | {r} | {wall:.2f} | {p50:.2f} | {p95:.1f} | {mx:.0f} | {cpu:.2f} | '
              f'{subs} | {n} |')
    return 0


if __name__ == '__main__':
    sys.exit(main())
