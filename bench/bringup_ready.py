"""
How long the graph takes to come up: each managed node starting itself, or managed.

Each round starts ``itrs_bringup`` on a copy of the params file (the PyBullet trailer
of ``config/graph.yaml`` by default; its store and policy in a fresh directory), once
with ``lifecycle_manager: false`` (every managed node configures and activates itself)
and once with ``true`` (they start unconfigured; the manager configures all, then
activates all). It times the start until every managed node has logged that it is
ready (and, with the manager, until the manager has), then the stop (SIGINT) until
itrs_bringup exits, and prints its exit code.

  python -m bench.bringup_ready [--rounds 2] [--params config/graph.yaml]
"""

from __future__ import annotations

import argparse
from pathlib import Path
import queue
import signal
import subprocess
import sys
import tempfile
import threading
import time

from bench.ros_env import localhost_ros
import yaml

MANAGED = ('simulator', 'trainer', 'decision')


def _lines(proc: subprocess.Popen, out: queue.Queue) -> None:
    for line in proc.stdout:
        out.put((time.monotonic(), line))
    out.put((time.monotonic(), None))


def one_run(params: Path, manage: bool, workdir: Path, timeout: float = 300.0) -> dict:
    data = yaml.safe_load(params.read_text())
    data.setdefault('itrs_bringup', {}).setdefault('ros__parameters', {})[
        'lifecycle_manager'] = manage
    trainer = data.setdefault('trainer', {}).setdefault('ros__parameters', {})
    trainer['store_path'] = str(workdir / 'store.sqlite')
    trainer['policy_path'] = str(workdir / 'policy.json')
    if 'decision' in data:
        data['decision'].setdefault('ros__parameters', {})['policy_path'] = trainer['policy_path']
    path = workdir / 'graph.yaml'
    path.write_text(yaml.safe_dump(data))
    nodes = data['itrs_bringup']['ros__parameters'].get('nodes') or list(MANAGED)
    waiting = {n for n in MANAGED if n in nodes} | ({'lifecycle_manager'} if manage else set())
    t0 = time.monotonic()
    proc = subprocess.Popen(['itrs_bringup', str(path)], stdout=subprocess.PIPE,
                            stderr=subprocess.STDOUT, text=True, cwd=workdir)
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=_lines, args=(proc, lines), daemon=True).start()
    ready_at = {}
    try:
        while waiting:
            at, line = lines.get(timeout=max(0.1, t0 + timeout - time.monotonic()))
            if line is None:
                raise RuntimeError(f'itrs_bringup exited with {proc.wait()} before ready')
            for name in list(waiting):
                if line.startswith(f'[{name}] ') and 'ready' in line:
                    ready_at[name] = at - t0
                    waiting.discard(name)
    except queue.Empty:
        proc.kill()
        raise RuntimeError(f'not ready within {timeout} s: {sorted(waiting)}') from None
    t_stop = time.monotonic()
    proc.send_signal(signal.SIGINT)
    code = proc.wait(timeout=60)
    return {'ready': max(ready_at.values()), 'stop': time.monotonic() - t_stop, 'code': code,
            'first_node_ready': min(v for k, v in ready_at.items() if k in MANAGED)}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--rounds', type=int, default=2)
    parser.add_argument('--params', default='config/graph.yaml')
    args = parser.parse_args(argv)
    localhost_ros(61)
    params = Path(args.params).resolve()
    print(f'params {params}, {args.rounds} rounds, each: self-started, then managed')
    print(f"{'round':>5} {'start-up':>12} {'first ready s':>14} {'all ready s':>12} "
          f"{'stop s':>7} {'exit':>5}")
    for r in range(args.rounds):
        for manage in (False, True):
            with tempfile.TemporaryDirectory(prefix='bringup_ready_') as tmp:
                res = one_run(params, manage, Path(tmp))
            how = 'managed' if manage else 'self-started'
            print(f"{r:>5} {how:>12} {res['first_node_ready']:>14.2f} {res['ready']:>12.2f} "
                  f"{res['stop']:>7.2f} {res['code']:>5}", flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
