"""
How a caller that spins its own executor should wait on a service's answer.

``itrs_cli``, the smoke client and the tests' client call a service and spin a
SingleThreadedExecutor until the answer's future is done. rclpy's
``spin_until_future_complete`` adds wake callbacks to the future and returns as soon as
it is done; the callbacks then wait as executor tasks that every later wait scans. A
bounded loop of ``spin_once`` runs them. This calls Simulate (trials) on a synthetic
simulator process ``--calls`` times with each way of waiting and prints the mean round
trip per block of calls and the executor's queued tasks at the end.

  python -m bench.future_wait [--calls 400] [--block 100]
"""

from __future__ import annotations

import argparse
import sys
import time

from bench.ros_env import synthetic_simulator
import numpy as np


def _wait_builtin(executor, future, timeout: float) -> None:
    executor.spin_until_future_complete(future, timeout_sec=timeout)


def _wait_spin_once(executor, future, timeout: float) -> None:
    deadline = time.monotonic() + timeout
    while not future.done() and time.monotonic() < deadline:
        executor.spin_once(timeout_sec=0.02)


WAYS = {'spin_until_future_complete': _wait_builtin, 'spin_once loop': _wait_spin_once}


def measure(wait, calls: int, timeout: float = 10.0) -> tuple[np.ndarray, int]:
    """Return each call's round trip (s) and the tasks left queued, on a fresh executor."""
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor

    from itrs_msgs.srv import Reset, Simulate

    context = Context()
    rclpy.init(context=context, signal_handler_options=rclpy.SignalHandlerOptions.NO)
    node = rclpy.create_node('future_wait_bench', context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    try:
        reset = node.create_client(Reset, 'sim/reset')
        simulate = node.create_client(Simulate, 'sim/simulate')
        deadline = time.monotonic() + 30.0
        while not (reset.service_is_ready() and simulate.service_is_ready()):
            if time.monotonic() > deadline:
                raise TimeoutError('the simulator service is not up within 30 s')
            executor.spin_once(timeout_sec=0.05)
        future = reset.call_async(Reset.Request())
        _wait_spin_once(executor, future, timeout)
        if not future.done() or not future.result().success:
            raise RuntimeError('the simulator did not answer Reset')
        state = future.result().state_id
        times = []
        for i in range(calls):
            request = Simulate.Request(state_id=state, action=i % 3, commit=False)
            t0 = time.monotonic()
            future = simulate.call_async(request)
            wait(executor, future, timeout)
            if not future.done():
                raise TimeoutError(f'no Simulate answer within {timeout} s (call {i})')
            times.append(time.monotonic() - t0)
        return np.asarray(times), len(executor._tasks)
    finally:
        executor.shutdown()
        node.destroy_node()
        rclpy.shutdown(context=context)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[1])
    ap.add_argument('--calls', type=int, default=400)
    ap.add_argument('--block', type=int, default=100, help='calls per printed mean')
    args = ap.parse_args(argv)
    rows = []
    with synthetic_simulator('88') as domain:
        print(f'calls={args.calls} domain={domain} (synthetic simulator, Simulate trials)')
        for name, wait in WAYS.items():
            times, queued = measure(wait, args.calls)
            ms = times * 1e3
            blocks = [ms[a:a + args.block].mean() for a in range(0, len(ms), args.block)]
            rows.append((name, blocks, queued))
    print(f'| wait | mean round trip per {args.block} calls, ms | tasks queued after |')
    print('|---|---|---|')
    for name, blocks, queued in rows:
        print(f'| {name} | {" / ".join(f"{b:.2f}" for b in blocks)} | {queued} |')
    return 0


if __name__ == '__main__':
    sys.exit(main())
