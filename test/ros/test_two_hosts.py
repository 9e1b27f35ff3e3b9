"""
Simulator and trainer on two hosts.

Network namespaces of this test joined by a veth pair, DDS over UDP only, discovery
limited to that link (its peer's address).
"""

import json
import os
import shutil
import subprocess

import pytest

pytestmark = pytest.mark.ros


def _ip(*args):
    return subprocess.run(['ip', *args], capture_output=True, text=True, timeout=20)


@pytest.fixture
def two_hosts():
    if shutil.which('ip') is None or os.geteuid() != 0:
        pytest.skip('two-host test needs root and iproute2 (ip netns) to create its namespaces')
    tag = f'{os.getpid() % 100000}'
    a, b = f'itrs_a{tag}', f'itrs_b{tag}'
    va, vb = f'itrsa{tag}'[:15], f'itrsb{tag}'[:15]
    net = f'10.231.{20 + os.getpid() % 200}'
    made = _ip('netns', 'add', a)
    if made.returncode != 0:
        pytest.skip(f'cannot create network namespaces here: {made.stderr.strip()}')
    try:
        steps = [('netns', 'add', b), ('link', 'add', va, 'type', 'veth', 'peer', 'name', vb),
                 ('link', 'set', va, 'netns', a), ('link', 'set', vb, 'netns', b),
                 ('-n', a, 'addr', 'add', f'{net}.1/24', 'dev', va),
                 ('-n', b, 'addr', 'add', f'{net}.2/24', 'dev', vb),
                 ('-n', a, 'link', 'set', 'lo', 'up'), ('-n', b, 'link', 'set', 'lo', 'up'),
                 ('-n', a, 'link', 'set', va, 'up'), ('-n', b, 'link', 'set', vb, 'up')]
        for step in steps:
            done = _ip(*step)
            if done.returncode != 0:
                pytest.skip(
                    f'cannot set up the veth link ({" ".join(step)}): {done.stderr.strip()}')
        yield {'a': (a, f'{net}.1'), 'b': (b, f'{net}.2')}
    finally:
        _ip('netns', 'del', a)
        _ip('netns', 'del', b)


def test_trainer_uses_a_simulator_on_another_host(procs, two_hosts, tmp_path):
    (ns_a, addr_a), (ns_b, addr_b) = two_hosts['a'], two_hosts['b']

    def env(peer):
        # Each namespace's only link is the veth pair: SUBNET discovery stays on it.
        return {'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET', 'ROS_STATIC_PEERS': peer,
                'FASTDDS_BUILTIN_TRANSPORTS': 'UDPv4'}

    sim = procs.start(['ip', 'netns', 'exec', ns_b, 'simulator', '--ros-args', '-p',
                       'backend:=synthetic'],
                      name='sim_host_b', env=env(addr_a))
    sim.wait_for('ready', 60)
    trainer = procs.start(['ip', 'netns', 'exec', ns_a, 'trainer', '--ros-args',
                           '-p', f'store_path:={tmp_path / "store.sqlite"}', '-p',
                           f'policy_path:={tmp_path / "p.json"}',
                           '-p', 'features_topic:=sim/features', '-p',
                           'actions:=[action_0, action_1, action_2]',
                           '-p', 'binariser:=identity', '-p', 'max_depth:=2'],
                          name='trainer_host_a', env=env(addr_b))
    trainer.wait_for('ready', 60)
    cli = procs.start(['ip', 'netns', 'exec', ns_a, 'itrs_cli', '--timeout', '60', 'train', '-k',
                       '4'],
                      name='cli_host_a', env=env(addr_b))
    assert cli.wait(timeout=90) == 0, cli.output()
    answer = json.loads(cli.stdout())
    assert answer['iterations_done'] == 4 and answer['dataset_size'] > 0
    assert answer['message']['simulators']['/']['served'] >= 4
    # the simulator is not reachable from this (the root) namespace: it is on the other host
    probe = procs.start(['itrs_cli', '--timeout', '3', 'reset'], name='cli_root_ns')
    assert probe.wait(timeout=30) == 3
