"""The README's main job.

First a smoke check of the middleware (two processes, a 64^3 grid and a Simulate call
over DDS), so a broken ROS set-up fails in seconds rather than after a training run.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time


def smoke_check(timeout: float = 60.0) -> dict:
    env = dict(os.environ)
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    server = subprocess.Popen(['smoke_server'], env=env, stdout=subprocess.PIPE,
                              stderr=subprocess.DEVNULL, text=True, start_new_session=True)
    try:
        client = subprocess.run(['smoke_client', '--ros-args', '-p', f'timeout:={timeout / 2}'],
                                env=env, capture_output=True, text=True, timeout=timeout)
        lines = client.stdout.strip().splitlines()
        result = json.loads(lines[-1]) if lines else {'error': client.stderr[-2000:]}
        result['ok'] = client.returncode == 0
        return result
    finally:
        server.terminate()
        try:
            server.wait(timeout=10)
        except subprocess.TimeoutExpired:
            server.kill()


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog='itrs_main', description=__doc__)
    parser.parse_args(argv)
    t0 = time.monotonic()
    print('[main] smoke check: VoxelGrid + Simulate across two processes over DDS', flush=True)
    result = smoke_check()
    if not result['ok']:
        print(f'[main] smoke check FAILED: {result}', flush=True)
        return 1
    print(f"[main] smoke check passed in {time.monotonic() - t0:.1f} s "
          f"(grid sha256 {result['sha256'][:12]}..., Simulate {result['simulate_ms']} ms)", flush=True)
    print('[main] the training graph is not part of this version yet: stopping after the smoke check.',
          flush=True)
    return 0


if __name__ == '__main__':
    sys.exit(main())
