"""
What a new world costs a simulator: a process restart against lifecycle transitions.

Each round starts a simulator process on the PyBullet trailer and times it until it
logs that it is ready, and until ``sim/describe`` answers this client (restart: the
imports, the trailer built, DDS discovery); then takes it out and back (deactivate,
activate); then gives it a new trailer seed through cleanup, a parameter change,
configure and activate, timed until ``sim/describe`` reports the new world's state
(reconfigure); then stops it (SIGINT).

  python -m bench.simulator_lifecycle [--boxes 300] [--rounds 3]
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import signal
import subprocess
import sys
import tempfile
import time

from bench.ros_env import localhost_ros


class Caller:
    """Service calls through clients made once (a new client would wait for discovery)."""

    def __init__(self, node):
        self.node = node
        self.clients = {}

    def call(self, srv_type, name: str, request, timeout: float):
        from itrs_ros.nodes.ros_common import answer_within
        client = self.clients.get(name)
        if client is None:
            client = self.clients[name] = self.node.create_client(srv_type, name)
        if not client.wait_for_service(timeout_sec=timeout):
            raise TimeoutError(f'service {name} not available')
        return answer_within(client, request, timeout)


def _serving(client, timeout: float = 300.0) -> dict:
    """Poll sim/describe until it answers success; return what it says."""
    from std_srvs.srv import Trigger
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        answer = client.call(Trigger, 'sim/describe', Trigger.Request(), timeout=timeout)
        if answer.success:
            return json.loads(answer.message)
        time.sleep(0.01)
    raise TimeoutError(f'the simulator did not serve within {timeout} s')


def _transition(client, label: str) -> None:
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState
    answer = client.call(ChangeState, 'simulator/change_state',
                         ChangeState.Request(transition=Transition(label=label)), timeout=300)
    if not answer.success:
        raise RuntimeError(f'transition {label} refused')


def _set_seed(client, seed: int) -> None:
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter
    answer = client.call(SetParameters, 'simulator/set_parameters', SetParameters.Request(
        parameters=[Parameter('seed', value=seed).to_parameter_msg()]), timeout=60)
    if not answer.results[0].successful:
        raise RuntimeError(answer.results[0].reason)


def run_round(client, boxes: int, seed: int) -> dict:
    log = tempfile.NamedTemporaryFile(prefix='simulator_', suffix='.log', delete=False)
    t0 = time.monotonic()
    proc = subprocess.Popen(['simulator', '--ros-args', '-p', f'n_boxes:={boxes}',
                             '-p', f'seed:={seed}'], stdout=log, stderr=subprocess.STDOUT,
                            start_new_session=True)
    try:
        ready = None
        while ready is None and time.monotonic() - t0 < 300:
            if 'ready:' in Path(log.name).read_text(errors='replace'):
                ready = time.monotonic() - t0
            time.sleep(0.01)
        first = _serving(client)
        restart = time.monotonic() - t0

        t1 = time.monotonic()
        _transition(client, 'deactivate')
        _transition(client, 'activate')
        _serving(client)
        out_and_back = time.monotonic() - t1

        t2 = time.monotonic()
        _transition(client, 'deactivate')
        _transition(client, 'cleanup')
        _set_seed(client, seed + 100)
        _transition(client, 'configure')
        _transition(client, 'activate')
        second = _serving(client)
        reconfigure = time.monotonic() - t2
        if second['state_id'] == first['state_id']:
            raise RuntimeError('the reconfigured simulator serves the old state')

        t3 = time.monotonic()
        proc.send_signal(signal.SIGINT)
        code = proc.wait(timeout=60)
        stop = time.monotonic() - t3
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait(timeout=10)
        log.close()
        os.unlink(log.name)
    return {'ready': ready, 'restart': restart, 'out_and_back': out_and_back,
            'reconfigure': reconfigure, 'stop': stop, 'exit': code}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--boxes', type=int, default=300)
    parser.add_argument('--rounds', type=int, default=3)
    args = parser.parse_args()
    localhost_ros(89)
    from itrs_ros.tools.main_job import Client

    spun = Client(['pick', 'sweep'])           # a node with a background executor
    rows = []
    try:
        for r in range(args.rounds):
            print(f'[simulator_lifecycle] round {r + 1}/{args.rounds} ...', flush=True)
            rows.append(run_round(Caller(spun.node), args.boxes, seed=r + 1))
    finally:
        spun.close()
    print(f'\n# bench/simulator_lifecycle.py --boxes {args.boxes} --rounds {args.rounds}: '
          'a PyBullet simulator process, seconds until sim/describe answers')
    print(f'{"round":>5s} {"ready":>6s} {"restart":>8s} {"out+back":>9s} {"reconfig":>9s} '
          f'{"stop":>6s} {"exit":>5s}')
    for i, row in enumerate(rows, 1):
        print(f'{i:5d} {row["ready"]:6.2f} {row["restart"]:8.2f} {row["out_and_back"]:9.3f} '
              f'{row["reconfigure"]:9.2f} {row["stop"]:6.2f} {row["exit"]:5d}')
    print('ready: process start to its "ready" log line; restart: process start to its '
          "first answer to this client (which knew the round before's process); out+back: "
          'deactivate, activate; reconfig: deactivate, cleanup, a new seed, configure, '
          'activate')
    return 0


if __name__ == '__main__':
    sys.exit(main())
