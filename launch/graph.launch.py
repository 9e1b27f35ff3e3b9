"""
Launch the node graph of ``config/graph.yaml``: ``ros2 launch itrs_ros graph.launch.py``.

The same graph ``itrs_bringup config/graph.yaml`` starts: the nodes listed under
``itrs_bringup.ros__parameters.nodes``, each reading its own section of the params
file. ``simulators:=N`` starts a pool: the primary simulator in the root namespace
(it holds the episode) and N-1 more in ``/sim_1`` ... with the same parameters; the
trainer and the recorder are told their namespaces.

Its launch arguments are ``params_file`` (the ROS params YAML; default: the installed
config/graph.yaml), ``simulators`` (the pool size; default: the file's
itrs_bringup.simulators, else 1), ``autostart`` (true or false for the managed
nodes: the simulators, the trainer and the decision node; default: the file's, else
true) and ``lifecycle_manager`` (true: the managed nodes start unconfigured and a
lifecycle manager configures, then activates them in order; default: the file's
itrs_bringup.lifecycle_manager, else false). The file's itrs_bringup.respawn (with
respawn_delay and respawn_max_retries) restarts the listed nodes when they exit, as
itrs_bringup does.
"""

from pathlib import Path

from ament_index_python.packages import get_package_share_directory
# the lifecycle nodes (they take autostart), the nodes told the pool, the manager's
# parameters (bring-up order, the recorder to wait for) and the respawn settings, as
# itrs_bringup's
from itrs_ros.nodes.node_main import launcher_env
from itrs_ros.tools.bringup import (MANAGED, manager_params, profiles_env, respawn_params,
                                    TOLD_THE_POOL)
from launch import LaunchDescription
from launch.actions import DeclareLaunchArgument, OpaqueFunction
from launch.substitutions import LaunchConfiguration
from launch_ros.actions import Node
import yaml

PACKAGE = 'itrs_ros'
# Node name -> executable in lib/itrs_ros (test_launch.py checks each one exists).
EXECUTABLES = {
    'simulator': 'simulator',
    'perception': 'perception',
    'trainer': 'trainer',
    'decision': 'decision',
    'episode_recorder': 'episode_recorder',
}


def _default_params_file() -> str:
    return str(Path(get_package_share_directory(PACKAGE)) / 'config' / 'graph.yaml')


def _section(data: dict, name: str) -> dict:
    return dict(((data.get(name) or {}).get('ros__parameters')) or {})


def _nodes(context):
    params_file = LaunchConfiguration('params_file').perform(context)
    data = yaml.safe_load(Path(params_file).read_text()) or {}
    bringup = _section(data, 'itrs_bringup')
    names = list(bringup.get('nodes') or [n for n in EXECUTABLES if n in data])
    unknown = [n for n in names if n not in EXECUTABLES]
    if unknown:
        raise ValueError(f'unknown nodes {unknown} in {params_file}: '
                         f'known are {list(EXECUTABLES)}')
    pool_arg = LaunchConfiguration('simulators').perform(context)
    try:
        pool_size = int(pool_arg) if pool_arg else int(bringup.get('simulators', 1))
    except ValueError:
        raise ValueError(f'simulators must be an integer >= 1, got {pool_arg!r}') from None
    if pool_size < 1:
        raise ValueError(f'simulators must be >= 1, got {pool_size}')
    pool = [f'/sim_{i}' for i in range(1, pool_size)]
    autostart_arg = LaunchConfiguration('autostart').perform(context).strip().lower()
    _flag(autostart_arg, 'autostart', True)
    autostart = {'autostart': autostart_arg == 'true'} if autostart_arg else {}
    manage = _flag(LaunchConfiguration('lifecycle_manager').perform(context), 'lifecycle_manager',
                   bringup.get('lifecycle_manager', False))
    if manage:
        if autostart_arg == 'true':
            raise ValueError('lifecycle_manager:=true starts the managed nodes unconfigured: '
                             'leave autostart empty or false')
        autostart = {'autostart': False}
    respawn, delay, retries = respawn_params(bringup, names)
    # the project's Fast DDS profiles, unless the user named some; launch's pid, so that
    # the nodes of a launch killed stop by themselves
    env = {**profiles_env(), **launcher_env()}

    def restart(name: str) -> dict:
        return ({'respawn': True, 'respawn_delay': delay, 'respawn_max_retries': retries}
                if name in respawn else {})

    actions = []
    for name in names:
        parameters = [params_file]
        if name in TOLD_THE_POOL and pool:
            parameters.append({'simulators': pool})
        if name in MANAGED and autostart:
            parameters.append(autostart)
        # Node for the MANAGED ones too: launch_ros's LifecycleNode gives launch an rclpy
        # node of its own, and with it launch aborted at Ctrl-C now and then.
        actions.append(Node(package=PACKAGE, executable=EXECUTABLES[name], name=name,
                            parameters=parameters, output='screen', emulate_tty=True,
                            additional_env=env, **restart(name)))
        if name == 'simulator':
            # A section keyed 'simulator' applies to /simulator only: the pool's
            # simulators get the same values as a dictionary.
            for ns in pool:
                actions.append(Node(package=PACKAGE, executable=EXECUTABLES['simulator'],
                                    name='simulator', namespace=ns,
                                    parameters=[{**_section(data, 'simulator'), **autostart}],
                                    output='screen', emulate_tty=True, additional_env=env,
                                    **restart(name)))
    if manage:
        actions.append(Node(package=PACKAGE, executable='lifecycle_manager',
                            name='lifecycle_manager',
                            parameters=[params_file, manager_params(names, pool)],
                            output='screen', emulate_tty=True, additional_env=env))
    return actions


def _flag(arg: str, name: str, default) -> bool:
    value = arg.strip().lower()
    if value not in ('', 'true', 'false'):
        raise ValueError(f'{name} must be true or false, got {arg!r}')
    return value == 'true' if value else bool(default)


def generate_launch_description() -> LaunchDescription:
    """Return the graph's launch description."""
    return LaunchDescription([
        DeclareLaunchArgument('params_file', default_value=_default_params_file(),
                              description='ROS params YAML of the graph'),
        DeclareLaunchArgument('simulators', default_value='',
                              description="simulator pool size (empty: the params file's)"),
        DeclareLaunchArgument('autostart', default_value='',
                              description='true or false for every managed node: false '
                                          'leaves them unconfigured for a lifecycle manager '
                                          "(empty: the params file's, else true)"),
        DeclareLaunchArgument('lifecycle_manager', default_value='',
                              description='true: start the managed nodes unconfigured and a '
                                          'lifecycle manager that brings them up in order '
                                          "(empty: the params file's, else false)"),
        OpaqueFunction(function=_nodes),
    ])
