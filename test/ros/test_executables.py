"""
Every installed executable resolves the way `ros2 run itrs_ros <name>` resolves it.

Each answers --help, whose list holds every parameter the node declares, and each node
stops cleanly on SIGINT and SIGTERM.
"""

import ast
import os
from pathlib import Path
import re
import signal
import subprocess

import pytest

pytestmark = pytest.mark.ros

ROOT = Path(__file__).resolve().parents[2]

# What each executable is: a 'node' spins until stopped; a 'tool' runs and exits.
# Every console script in setup.py must be listed here.
KINDS = {
    'simulator': 'node',
    'perception': 'node',
    'decision': 'node',
    'trainer': 'node',
    'episode_recorder': 'node',
    'lifecycle_manager': 'node',
    'itrs_bringup': 'tool',
    'itrs_cli': 'tool',
    'smoke_server': 'node',
    'smoke_client': 'tool',
}


# Arguments a node needs to start on its own in a test (placeholders: {tmp}).
NODE_ARGS = {
    'simulator': ['-p', 'backend:=synthetic'],
    'episode_recorder': ['-p', 'bag_path:={tmp}/bag'],
    'decision': ['-p', 'policy_path:={tmp}/missing_policy.json'],
    'trainer': ['-p', 'store_path:={tmp}/store.sqlite'],
}


def console_scripts() -> dict[str, str]:
    tree = ast.parse((ROOT / 'setup.py').read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and any(getattr(t, 'id', None) == 'CONSOLE_SCRIPTS'
                                                for t in node.targets):
            entries = ast.literal_eval(node.value)
            return {e.split('=')[0].strip(): e.split('=')[1].strip() for e in entries}
    raise AssertionError('setup.py has no CONSOLE_SCRIPTS list')


def ros2_run_path(executable: str) -> Path:
    # ros2run: prefix = ament_index_python.get_package_prefix(pkg); exe in prefix/lib/pkg.
    from ament_index_python.packages import get_package_prefix
    return Path(get_package_prefix('itrs_ros')) / 'lib' / 'itrs_ros' / executable


def test_every_console_script_is_classified():
    assert set(console_scripts()) == set(KINDS)


def test_package_is_indexed_like_an_ament_package():
    from ament_index_python.packages import get_package_share_directory
    share = Path(get_package_share_directory('itrs_ros'))
    assert (share / 'package.xml').is_file()
    assert 'ament_python' in (share / 'package.xml').read_text()
    assert Path(get_package_share_directory('itrs_msgs'), 'msg', 'VoxelGrid.msg').is_file()


@pytest.mark.parametrize('executable', sorted(KINDS))
def test_executable_resolves_and_answers_help(executable):
    path = ros2_run_path(executable)
    assert path.is_file(), path
    assert os.access(path, os.X_OK), path
    done = subprocess.run([str(path), '--help'], capture_output=True, text=True, timeout=60)
    assert done.returncode == 0, done.stderr
    assert 'usage:' in done.stdout
    if KINDS[executable] == 'node':
        assert '--ros-args' in done.stdout and '--params-file' in done.stdout
    assert 'Traceback' not in done.stderr


@pytest.mark.parametrize('sig', [signal.SIGINT, signal.SIGTERM], ids=['SIGINT', 'SIGTERM'])
@pytest.mark.parametrize('executable', sorted(e for e, k in KINDS.items() if k == 'node'))
def test_node_runs_and_stops_cleanly_on_signal(executable, sig, procs, ros_client, tmp_path):
    probe_name = f'probe_{executable}'
    extra = [a.format(tmp=tmp_path) for a in NODE_ARGS.get(executable, [])]
    proc = procs.start([str(ros2_run_path(executable)), '--ros-args',
                        '-r', f'__node:={probe_name}', *extra],
                       name=executable)
    assert ros_client.spin_until(lambda: probe_name in ros_client.node.get_node_names(),
                                 timeout=30), \
        proc.output()
    assert proc.stop(sig) == 0, proc.output()
    assert 'Traceback' not in proc.stderr(), proc.stderr()


# Declared by rclpy itself for every node, or the standard qos_overrides.* family
# (--help describes the family once).
RCLPY_OWN = ('use_sim_time', 'start_type_description_service')


@pytest.mark.parametrize('executable', sorted(e for e, k in KINDS.items()
                                              if k == 'node' and e != 'smoke_server'))
def test_help_lists_every_parameter_the_node_declares(executable, procs, ros_client, tmp_path):
    from rcl_interfaces.srv import ListParameters

    extra = [a.format(tmp=tmp_path) for a in NODE_ARGS.get(executable, [])]
    proc = procs.start([str(ros2_run_path(executable)), '--ros-args',
                        '-r', f'__node:=probe_{executable}', *extra], name=executable)
    answer = ros_client.request(ListParameters, f'/probe_{executable}/list_parameters',
                                ListParameters.Request(), timeout=30)
    declared = {n for n in answer.result.names
                if n not in RCLPY_OWN and not n.startswith('qos_overrides.')}
    assert declared, proc.output()
    shown = subprocess.run([str(ros2_run_path(executable)), '--help'], capture_output=True,
                           text=True, timeout=60).stdout
    missing = sorted(n for n in declared if not re.search(rf'(^|\s){re.escape(n)}\b', shown))
    assert not missing, f'{executable} --help does not list {missing}:\n{shown}'
    assert proc.stop(signal.SIGINT) == 0, proc.output()


@pytest.mark.parametrize('ros_args,said', [(['-p'], 'bad ROS arguments'),
                                           (['-p', 'x:=[1,'], 'bad ROS arguments'),
                                           (['--no-such-flag'], 'unknown ROS arguments')],
                         ids=['trailing-p', 'unparsable-value', 'unknown-flag'])
@pytest.mark.parametrize('executable', sorted(e for e, k in KINDS.items() if k == 'node'))
def test_node_rejects_malformed_ros_arguments_in_one_line(executable, ros_args, said):
    done = subprocess.run([str(ros2_run_path(executable)), '--ros-args', *ros_args],
                          capture_output=True, text=True, timeout=60)
    assert done.returncode == 2, done.stderr
    assert f'{executable}: error: {said}' in done.stderr
    assert 'Traceback' not in done.stderr
