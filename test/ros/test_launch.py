"""
The launch file ``launch/graph.launch.py``: installed, with executables that exist.

Where ``launch_ros`` is installed, it starts the graph and stops it cleanly on Ctrl-C.
"""

import ast
import importlib.util
import os
from pathlib import Path
import shutil
import signal
import sys
import time

import pytest
from test_executables import console_scripts, ros2_run_path
import yaml

pytestmark = pytest.mark.ros

ROOT = Path(__file__).resolve().parents[2]
LAUNCH_FILE = ROOT / 'launch' / 'graph.launch.py'
HAVE_LAUNCH_ROS = importlib.util.find_spec('launch_ros') is not None


def launch_executables() -> set[str]:
    """Every executable the launch file names: its EXECUTABLES table and literal keywords."""
    tree = ast.parse(LAUNCH_FILE.read_text())
    names = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and any(getattr(t, 'id', None) == 'EXECUTABLES'
                                                for t in node.targets):
            names |= set(ast.literal_eval(node.value).values())
        if isinstance(node, ast.keyword) and node.arg == 'executable' \
                and isinstance(node.value, ast.Constant):
            names.add(node.value.value)
    return names


def launch_table() -> dict:
    tree = ast.parse(LAUNCH_FILE.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Assign) and any(getattr(t, 'id', None) == 'EXECUTABLES'
                                                for t in node.targets):
            return ast.literal_eval(node.value)
    raise AssertionError('the launch file has no EXECUTABLES table')


def test_every_executable_the_launch_file_names_exists():
    names = launch_executables()
    assert names, 'the launch file names no executable'
    scripts = console_scripts()
    for name in sorted(names):
        assert name in scripts, f'{name} is not a console script of setup.py'
        path = ros2_run_path(name)
        assert path.is_file() and os.access(path, os.X_OK), path


def test_the_default_graph_has_a_launch_entry_for_every_node():
    data = yaml.safe_load((ROOT / 'config' / 'graph.yaml').read_text())
    listed = data['itrs_bringup']['ros__parameters']['nodes']
    assert set(listed) <= set(launch_table())


def test_launch_file_is_installed_to_the_share_directory():
    from ament_index_python.packages import get_package_share_directory
    installed = Path(get_package_share_directory('itrs_ros')) / 'launch' / 'graph.launch.py'
    assert installed.is_file()
    assert installed.read_text() == LAUNCH_FILE.read_text()
    package_xml = Path(get_package_share_directory('itrs_ros')) / 'package.xml'
    assert 'launch_ros' in package_xml.read_text()


LAUNCH_RUNNER = """
import sys
from launch import LaunchService
from launch.actions import IncludeLaunchDescription
from launch.launch_description_sources import PythonLaunchDescriptionSource
service = LaunchService(argv=[])
service.include_launch_description(IncludeLaunchDescription(
    PythonLaunchDescriptionSource(sys.argv[1]),
    launch_arguments={'params_file': sys.argv[2], 'simulators': sys.argv[3]}.items()))
sys.exit(service.run())
"""


def _launch_pool_of_two(tmp_path) -> list[str]:
    """Return the command that launches a simulator pool of two, perception and decision."""
    from ament_index_python.packages import get_package_share_directory

    params = tmp_path / 'graph.yaml'
    params.write_text(yaml.safe_dump({
        'itrs_bringup': {'ros__parameters': {'nodes': ['simulator', 'perception', 'decision']}},
        'simulator': {'ros__parameters': {'backend': 'synthetic', 'seed': 3}},
        'perception': {'ros__parameters': {}},
        'decision': {'ros__parameters': {'policy_path': str(tmp_path / 'none.json'),
                                         'features_topic': 'sim/features'}},
    }))
    installed = Path(get_package_share_directory('itrs_ros')) / 'launch' / 'graph.launch.py'
    if shutil.which('ros2'):
        return ['ros2', 'launch', str(installed), f'params_file:={params}', 'simulators:=2']
    return [sys.executable, '-c', LAUNCH_RUNNER, str(installed), str(params), '2']


@pytest.mark.skipif(not HAVE_LAUNCH_ROS, reason='launch_ros is not installed: it is on no package '
                    'registry; ../shared/ROS2_FROM_PYPI.md says how to try it by hand')
def test_launch_file_starts_the_graph_and_stops_cleanly_on_ctrl_c(procs, ros_client, tmp_path):
    # no profiles file named: the launch file gives every node the project's
    launch = procs.start(_launch_pool_of_two(tmp_path), name='launch',
                         env={'FASTRTPS_DEFAULT_PROFILES_FILE': ''})
    expected = {'simulator', 'perception', 'decision'}
    assert ros_client.spin_until(
        lambda: expected <= set(ros_client.node.get_node_names())
        and ('simulator', '/sim_1') in ros_client.node.get_node_names_and_namespaces(), 90), \
        launch.output()[-3000:]
    from ros_harness import child_pids, environ_of
    nodes = child_pids(launch.pid)
    given = {environ_of(p).get('FASTRTPS_DEFAULT_PROFILES_FILE') for p in nodes}
    assert len(nodes) == 4 and len(given) == 1, (nodes, given)
    assert Path(given.pop()).read_text() == (ROOT / 'config' / 'fastdds_profiles.xml').read_text()
    # Ctrl-C in a terminal: SIGINT to the whole process group, then once more.
    for _ in range(2):
        os.killpg(launch.pid, signal.SIGINT)
        time.sleep(0.05)
    assert launch.wait(60) == 0, launch.output()[-3000:]
    out = launch.output()
    assert 'Traceback' not in out and 'KeyboardInterrupt' not in out, out[-3000:]
    assert 'process has died' not in out, out[-3000:]       # launch's word for exit != 0


@pytest.mark.skipif(not HAVE_LAUNCH_ROS, reason='launch_ros is not installed: it is on no package '
                    'registry; ../shared/ROS2_FROM_PYPI.md says how to try it by hand')
def test_nodes_launched_stop_cleanly_by_themselves_when_launch_is_killed(
        procs, ros_client, tmp_path):
    from ros_harness import kill_the_launcher
    codes, said, launcher = kill_the_launcher(procs, ros_client, _launch_pool_of_two(tmp_path),
                                              ['simulator', 'perception', 'decision'], tmp_path,
                                              timeout=90)
    assert len(codes) == 4 and set(codes.values()) == {0}, codes
    assert said.count(f'its launcher (pid {launcher}) is gone: stopping as on SIGINT') == 4, said
