"""
Measure a trainer's simulations per minute with 1 and with 2 simulator processes.

Both on the PyBullet trailer with the same seeds; also the trainer's own overhead per
dispatched call.

Every configuration runs the whole graph as separate processes over DDS: simulators,
perception (of the primary), trainer. The trainer uses the Naive rule (every action of
every state is simulated) so each state offers n trials to spread over the pool; the
same trailer seed gives the same states in both configurations. The overhead is
measured on the replay backend, whose simulations cost microseconds.

  python -m bench.sim_pool [--iterations 12] [--boxes 300]
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path
import sys
import tempfile
import time

from bench.ros_env import localhost_ros
import yaml

ROOT = Path(__file__).resolve().parents[1]


def params(tmp: Path, n_sims: int, backend: dict, trainer: dict) -> Path:
    tag = f"{backend['backend']}_{n_sims}"
    data = {
        'itrs_bringup': {'ros__parameters': {'simulators': n_sims}},
        'simulator': {'ros__parameters': backend},
        'perception': {'ros__parameters': {}},
        'trainer': {'ros__parameters': {'store_path': str(tmp / f'store_{tag}.sqlite'),
                                        'policy_path': str(tmp / f'policy_{tag}.json'),
                                        'simulate_timeout': 600.0, **trainer}},
    }
    path = tmp / f'graph_{tag}.yaml'
    path.write_text(yaml.safe_dump(data))
    return path


def run(tmp: Path, n_sims: int, iterations: int, backend: dict, trainer: dict, nodes) -> dict:
    from itrs_msgs.srv import TrainStep
    from itrs_ros.tools.bringup import Graph
    from itrs_ros.tools.main_job import Client

    graph = Graph(params(tmp, n_sims, backend, trainer), nodes,
                  log_dir=tmp / f'logs_{backend["backend"]}_{n_sims}', echo=False)
    graph.start_all()
    client = None
    try:
        graph.wait_ready(240)
        client = Client(trainer.get('actions', ['pick', 'sweep']))
        warm = client.call(TrainStep, 'itrs/train_step', TrainStep.Request(iterations=1),
                           timeout=3600)
        assert warm.success, warm.message
        t0 = time.monotonic()
        answer = client.call(TrainStep, 'itrs/train_step',
                             TrainStep.Request(iterations=iterations), timeout=3600)
        seconds = time.monotonic() - t0
        assert answer.success, answer.message
        info = json.loads(answer.message)
        sims = answer.selection_simulations + answer.transition_simulations
        return {'simulators': n_sims, 'seconds': seconds, 'simulations': sims,
                'commits': answer.iterations_done, 'per_minute': 60.0 * sims / seconds,
                'served': info['simulators']}
    finally:
        if client is not None:
            client.close()
        graph.stop()


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--iterations', type=int, default=12)
    parser.add_argument('--boxes', type=int, default=300)
    parser.add_argument('--overhead-iterations', type=int, default=150)
    args = parser.parse_args()
    localhost_ros(88)
    tmp = Path(tempfile.mkdtemp(prefix='sim_pool_'))
    trainer = {'method': 'naive', 'actions': ['pick', 'sweep'], 'binariser': 'thermometer',
               'max_depth': 2, 'features_topic': 'perception/features', 'seed': 5}
    trailer = {'backend': 'trailer', 'n_boxes': args.boxes, 'seed': 5}
    rows = []
    for n in (1, 2):
        print(f'[sim_pool] PyBullet, {n} simulator(s): {args.iterations} states ...', flush=True)
        rows.append(run(tmp, n, args.iterations, trailer, trainer,
                        ['simulator', 'perception', 'trainer']))

    from itrs_ros.core.store import Store
    from sim_bridge.random_table import random_oracle_table
    table = random_oracle_table(n_episodes=4, length=args.overhead_iterations + 5, n_actions=2,
                                dim=65, seed=1)
    with Store(tmp / 'table.sqlite') as store:
        table.to_store(store)
    replay = {'backend': 'replay', 'replay_path': str(tmp / 'table.sqlite')}
    over = {**trainer, 'actions': list(table.action_names), 'features_topic': 'sim/features',
            'transition': 'stream'}
    overhead = []
    for n in (1, 2):
        print(f'[sim_pool] replay backend, {n} simulator(s): trainer overhead ...', flush=True)
        overhead.append(run(tmp, n, args.overhead_iterations, replay, over,
                            ['simulator', 'trainer']))

    print(f'\n# bench/sim_pool.py --iterations {args.iterations} --boxes {args.boxes}: '
          f'trainer with the Naive rule, {len(trainer["actions"])} actions, separate '
          'processes over DDS on localhost')
    print(f'{"backend":9s} {"sims":>5s} {"states":>6s} {"seconds":>8s} {"sims/min":>9s} '
          f'{"served per simulator"}')
    for label, group in (('pybullet', rows), ('replay', overhead)):
        for r in group:
            served = {k: v['served'] for k, v in r['served'].items()}
            print(f'{label:9s} {r["simulators"]:5d} {r["commits"]:6d} {r["seconds"]:8.1f} '
                  f'{r["per_minute"]:9.1f} {served}')
    speedup = rows[1]['per_minute'] / rows[0]['per_minute']
    print(f'\nPyBullet throughput, 2 simulators / 1: {speedup:.2f}x')
    for r in overhead:
        calls = sum(v['served'] for v in r['served'].values())
        print(f'trainer overhead with {r["simulators"]} simulator(s), replay backend: '
              f'{1e3 * r["seconds"] / calls:.2f} ms per dispatched call ({calls} calls, '
              'retraining included)')
    return 0


if __name__ == '__main__':
    sys.exit(main())
