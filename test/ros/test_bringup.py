"""
Tests of itrs_bringup.

It starts a graph from a params YAML as separate processes, forwards signals, and fails
loudly when a node dies.
"""

import os
import signal
import time

import pytest
from ros_harness import child_pids, environ_of, kill_the_launcher, train_step, wait_recorded
import yaml

pytestmark = pytest.mark.ros


def _params(tmp_path, nodes):
    data = {
        'itrs_bringup': {'ros__parameters': {'nodes': nodes}},
        'simulator': {'ros__parameters': {'backend': 'synthetic', 'seed': 4}},
        'decision': {'ros__parameters': {'policy_path': str(tmp_path / 'none.json'),
                                         'features_topic': 'sim/features'}},
        'perception': {'ros__parameters': {}},
    }
    path = tmp_path / 'graph.yaml'
    path.write_text(yaml.safe_dump(data))
    return path


def _wait_nodes(ros_client, names, timeout=60):
    return ros_client.spin_until(lambda: set(names) <= set(ros_client.node.get_node_names()),
                                 timeout)


def test_graph_comes_up_from_the_params_file_and_stops_on_sigint(procs, ros_client, tmp_path):
    from itrs_msgs.msg import Features
    from itrs_ros.nodes.ros_common import latched_qos

    bringup = procs.start(['itrs_bringup',
                           str(_params(tmp_path, ['simulator', 'perception', 'decision']))],
                          name='bringup')
    assert _wait_nodes(ros_client, ['simulator', 'perception', 'decision']), bringup.output()
    got = []
    ros_client.node.create_subscription(Features, 'sim/features', got.append, latched_qos())
    assert ros_client.spin_until(lambda: bool(got), 30), bringup.output()[-3000:]
    # the params file reached the simulator: seed 4 is the synthetic stream it serves
    from itrs_ros.core.synthetic import SyntheticProblem
    truth = SyntheticProblem(seed=4)
    truth.reset(4)
    assert got[-1].state_id == truth.state_id
    children = child_pids(bringup.pid)
    assert len(children) == 3, children
    assert bringup.stop(signal.SIGINT, timeout=30) == 0, bringup.output()[-6000:]
    out = bringup.output()
    assert '[simulator]' in out and 'Traceback' not in out, out[-6000:]
    left = [p for p in children if os.path.exists(f'/proc/{p}')]
    assert not left, [_stat(p) for p in left]                 # every node process is gone


@pytest.mark.parametrize('chosen', ['', '/etc/my_profiles.xml'])
def test_every_node_gets_the_project_dds_profiles_unless_the_user_chose_some(
        procs, ros_client, tmp_path, chosen):
    from pathlib import Path

    bringup = procs.start(['itrs_bringup', str(_params(tmp_path, ['simulator', 'decision']))],
                          name='bringup', env={'FASTRTPS_DEFAULT_PROFILES_FILE': chosen})
    assert _wait_nodes(ros_client, ['simulator', 'decision']), bringup.output()[-3000:]
    given = {environ_of(p).get('FASTRTPS_DEFAULT_PROFILES_FILE') for p in child_pids(bringup.pid)}
    assert len(given) == 1, given
    (path,) = given
    if chosen:
        assert path == chosen
    else:
        project = Path(__file__).resolve().parents[2] / 'config' / 'fastdds_profiles.xml'
        assert Path(path).read_text() == project.read_text(), path
    assert bringup.stop(signal.SIGINT, timeout=30) == 0, bringup.output()[-3000:]


def _stat(pid):
    try:
        with open(f'/proc/{pid}/stat') as f:
            return f.read()
    except OSError:
        return f'{pid} gone'


def _kill_simulator(bringup) -> None:
    """SIGKILL the one simulator process that itrs_bringup started."""
    sim = [p for p in child_pids(bringup.pid)
           if 'lib/itrs_ros/simulator' in open(f'/proc/{p}/cmdline').read()]
    assert len(sim) == 1, sim
    os.kill(sim[0], signal.SIGKILL)


def test_a_node_killed_brings_the_graph_down_with_an_error(procs, ros_client, tmp_path):
    bringup = procs.start(['itrs_bringup', str(_params(tmp_path, ['simulator', 'decision']))],
                          name='bringup')
    assert _wait_nodes(ros_client, ['simulator', 'decision']), bringup.output()
    children = child_pids(bringup.pid)
    assert len(children) == 2
    sim_pid = [p for p in children if 'simulator' in open(f'/proc/{p}/cmdline').read()][0]
    os.kill(sim_pid, signal.SIGKILL)
    assert bringup.wait(timeout=30) == 1
    assert 'node simulator exited with code -9' in bringup.stderr()
    time.sleep(0.5)
    assert all(not os.path.exists(f'/proc/{p}') or 'Z' in open(f'/proc/{p}/stat').read().split()[2]
               for p in children)


def test_nodes_whose_launcher_is_killed_stop_cleanly_by_themselves(procs, ros_client, tmp_path):
    codes, said, launcher = kill_the_launcher(
        procs, ros_client, ['itrs_bringup', str(_params(tmp_path, ['simulator', 'decision']))],
        ['simulator', 'decision'], tmp_path)
    assert len(codes) == 2 and set(codes.values()) == {0}, codes
    assert said.count(f'its launcher (pid {launcher}) is gone: stopping as on SIGINT') == 2, said
    assert ros_client.spin_until(
        lambda: not {'simulator', 'decision'} & set(ros_client.node.get_node_names()), 30)


def test_unknown_node_in_the_params_file_is_a_clear_error(procs, tmp_path):
    path = _params(tmp_path, ['simulator', 'planner'])
    bringup = procs.start(['itrs_bringup', str(path)], name='bringup')
    assert bringup.wait(timeout=30) == 2
    assert "unknown nodes ['planner']" in bringup.stderr()
    assert 'Traceback' not in bringup.stderr()


@pytest.mark.parametrize('setting,said', [
    ({'respawn': ['trainer']}, "respawn names ['trainer'], which the graph does not start"),
    ({'respawn': 'simulator'}, 'respawn must list node names'),
    ({'respawn': ['simulator'], 'respawn_delay': -1}, 'respawn_delay must be a number >= 0'),
    ({'respawn': ['simulator'], 'respawn_max_retries': 1.5},
     'respawn_max_retries must be an integer')], ids=['absent', 'no-list', 'delay', 'retries'])
def test_a_bad_respawn_setting_is_a_clear_error(procs, tmp_path, setting, said):
    path = _params(tmp_path, ['simulator'])
    data = yaml.safe_load(path.read_text())
    data['itrs_bringup']['ros__parameters'].update(setting)
    path.write_text(yaml.safe_dump(data))
    bringup = procs.start(['itrs_bringup', str(path)], name='bringup')
    assert bringup.wait(timeout=30) == 2
    assert said in bringup.stderr() and 'Traceback' not in bringup.stderr(), bringup.stderr()


def test_bringup_starts_a_simulator_pool_for_the_trainer(procs, ros_client, tmp_path):
    import json

    from itrs_msgs.srv import TrainStep

    data = {
        'itrs_bringup': {'ros__parameters': {'nodes': ['simulator', 'trainer'], 'simulators': 2}},
        'simulator': {'ros__parameters': {'backend': 'synthetic', 'seed': 4}},
        'trainer': {'ros__parameters': {'store_path': str(tmp_path / 's.sqlite'),
                                        'policy_path': str(tmp_path / 'p.json'),
                                        'features_topic': 'sim/features', 'binariser': 'identity',
                                        'actions': ['action_0', 'action_1', 'action_2']}},
    }
    path = tmp_path / 'pool.yaml'
    path.write_text(yaml.safe_dump(data))
    bringup = procs.start(['itrs_bringup', str(path)], name='bringup')
    assert _wait_nodes(ros_client, ['simulator', 'trainer']), bringup.output()
    assert ros_client.spin_until(
        lambda: ('simulator', '/sim_1') in ros_client.node.get_node_names_and_namespaces(), 60)
    bringup.wait_for(r'\[trainer\].*simulator /sim_1 is up', 60)
    client = ros_client.node.create_client(TrainStep, 'itrs/train_step')
    answer = ros_client.call(client, TrainStep.Request(iterations=10), timeout=120)
    assert answer.success, answer.message
    served = json.loads(answer.message)['simulators']
    assert set(served) == {'/', '/sim_1'} and served['/sim_1']['served'] > 0
    assert '[simulator_sim_1]' in bringup.output()
    assert bringup.stop(signal.SIGINT, timeout=30) == 0, bringup.output()


def _managed_params(tmp_path, backend='synthetic'):
    data = {
        'itrs_bringup': {'ros__parameters': {
            'nodes': ['simulator', 'trainer', 'decision', 'episode_recorder'],
            'simulators': 2, 'lifecycle_manager': True}},
        'episode_recorder': {'ros__parameters': {'bag_path': str(tmp_path / 'bag'), 'topics': [
            '/simulator/transition_event', '/trainer/transition_event']}},
        'simulator': {'ros__parameters': {'backend': backend, 'seed': 4}},
        'trainer': {'ros__parameters': {'store_path': str(tmp_path / 's.sqlite'),
                                        'policy_path': str(tmp_path / 'p.json'),
                                        'features_topic': 'sim/features', 'binariser': 'identity',
                                        'actions': ['action_0', 'action_1', 'action_2']}},
        'decision': {'ros__parameters': {'policy_path': str(tmp_path / 'p.json')}},
        'lifecycle_manager': {'ros__parameters': {'transition_timeout': 20.0}},
    }
    path = tmp_path / 'managed.yaml'
    path.write_text(yaml.safe_dump(data))
    return path


def test_bringup_with_the_lifecycle_manager_starts_the_managed_nodes_through_it(
        procs, ros_client, tmp_path):
    import json

    from rcl_interfaces.srv import GetParameters
    from std_srvs.srv import Trigger

    bringup = procs.start(['itrs_bringup', str(_managed_params(tmp_path))], name='bringup')
    bringup.wait_for(r'\[lifecycle_manager\].*ready: startup', 90)
    out = bringup.output()
    for label in ('simulator', 'simulator_sim_1', 'trainer', 'decision'):
        assert f'[{label}] ' in out and 'autostart is false' in out, out[-4000:]
    active = ros_client.request(Trigger, '/lifecycle_manager/is_active', Trigger.Request())
    assert active.success, active.message
    assert list(json.loads(active.message)) == ['/simulator', '/sim_1/simulator', '/trainer',
                                                '/decision']
    # the file's own section reached the manager beside the names bringup gave it
    got = ros_client.request(GetParameters, '/lifecycle_manager/get_parameters',
                             GetParameters.Request(names=['transition_timeout']))
    assert got.values[0].double_value == 20.0
    answer = train_step(ros_client, 6)
    assert answer.success, answer.message

    # the recorder follows the pool's second simulator too (told by bringup, as the
    # trainer is); the events are volatile, so it must have matched their publisher first
    from itrs_msgs.srv import ManageNodes
    assert ros_client.spin_until(lambda: ros_client.node.count_subscribers(
        '/sim_1/simulator/transition_event') >= 1, 30)
    for command in (ManageNodes.Request.PAUSE, ManageNodes.Request.RESUME):
        done = ros_client.request(ManageNodes, '/lifecycle_manager/manage_nodes',
                                  ManageNodes.Request(command=command))
        assert done.success, done.message
    wait_recorded(ros_client, {'/sim_1/simulator/transition_event': 4,
                               '/trainer/transition_event': 4}, 30)
    assert bringup.stop(signal.SIGINT, timeout=30) == 0, bringup.output()[-6000:]
    assert 'Traceback' not in bringup.output()
    from itrs_ros.tools.bag import read_messages
    events = [m.goal_state.label for _, _, m in read_messages(
        tmp_path / 'bag', ['/sim_1/simulator/transition_event'])]
    assert events[-4:] == ['deactivating', 'inactive', 'activating', 'active'], events
    # the manager waited for the recorder before its startup: the bag holds the bring-up
    up = ['configuring', 'inactive', 'activating', 'active']
    for topic in ('/simulator/transition_event', '/sim_1/simulator/transition_event',
                  '/trainer/transition_event'):
        events = [m.goal_state.label for _, _, m in read_messages(tmp_path / 'bag', [topic])]
        assert events[:4] == up, (topic, events)
    assert 'the recorder (/recorder/status) records' in bringup.output()


def test_a_startup_the_manager_cannot_finish_brings_the_graph_down(procs, tmp_path):
    bringup = procs.start(['itrs_bringup', str(_managed_params(tmp_path, backend='nope'))],
                          name='bringup')
    assert bringup.wait(timeout=90) == 1, bringup.output()[-4000:]
    err = bringup.stderr()
    assert 'the lifecycle manager could not bring the graph up' in err, err
    assert 'configure /simulator refused or failed' in err
    assert 'backend must be one of' in bringup.output()


def test_a_respawned_simulator_is_brought_back_and_training_goes_on(procs, ros_client, tmp_path):
    path = _managed_params(tmp_path)
    data = yaml.safe_load(path.read_text())
    data['itrs_bringup']['ros__parameters'].update(
        nodes=['simulator', 'trainer', 'decision'], simulators=1, respawn=['simulator'],
        respawn_delay=0.5, respawn_max_retries=1)
    path.write_text(yaml.safe_dump(data))
    bringup = procs.start(['itrs_bringup', str(path)], name='bringup')
    bringup.wait_for(r'\[lifecycle_manager\].*ready: startup', 90)
    assert train_step(ros_client, 3).success

    _kill_simulator(bringup)
    bringup.wait_for(r'simulator exited with code -9: respawning it in 0.5 s \(1 of 1\)', 30)
    bringup.wait_for(r'\[lifecycle_manager\].*brought /simulator back: configure, activate', 60)
    answer = train_step(ros_client, 3)
    assert answer.success, answer.message
    # once more than respawn_max_retries: the graph stops, saying so
    _kill_simulator(bringup)
    assert bringup.wait(timeout=60) == 1, bringup.output()[-4000:]
    assert 'node simulator exited with code -9 after its last respawn (1 of 1)' in bringup.stderr()


@pytest.mark.timeout(360)
def test_a_step_under_way_goes_on_through_a_respawn_of_its_simulator(procs, ros_client, tmp_path):
    import json

    path = _managed_params(tmp_path)
    data = yaml.safe_load(path.read_text())
    data['itrs_bringup']['ros__parameters'].update(
        nodes=['simulator', 'trainer'], simulators=1, respawn=['simulator'], respawn_delay=0.5)
    data['trainer']['ros__parameters'].update(simulate_timeout=150.0, set_aside=150.0)
    path.write_text(yaml.safe_dump(data))
    bringup = procs.start(['itrs_bringup', str(path)], name='bringup')
    bringup.wait_for(r'\[lifecycle_manager\].*ready: startup', 90)
    from std_srvs.srv import Trigger

    def under_way():
        status = json.loads(ros_client.request(Trigger, 'itrs/status', Trigger.Request()).message)
        return status['busy'] and (status['step'] or {}).get('iterations_done', 0) >= 5

    assert not under_way()                # the status client is matched before the step
    step = procs.start(['itrs_cli', '--timeout', '300', 'train', '-k', '300'], name='cli_train')
    deadline = time.monotonic() + 60
    while not under_way():
        assert step.proc.poll() is None and time.monotonic() < deadline, (
            step.output()[-3000:] + bringup.output()[-3000:])
        time.sleep(0.05)
    _kill_simulator(bringup)
    t0 = time.monotonic()
    assert step.wait(timeout=250) == 0, step.output()[-3000:] + bringup.output()[-3000:]
    took = time.monotonic() - t0
    answer = json.loads(step.stdout())
    assert answer['success'] and answer['message']['totals']['iterations'] == 300
    out = bringup.output()
    assert 'simulator exited with code -9: respawning it' in out
    assert 'brought /simulator back' in out
    # neither simulate_timeout nor set_aside (150 s each) was waited out
    assert took < 100, (took, out[-3000:])
    assert bringup.stop(signal.SIGINT, timeout=30) == 0, bringup.output()[-3000:]


def test_a_supervised_graph_respawns_while_its_caller_is_busy(domain_id, monkeypatch, tmp_path):
    """The main job's way: ``supervise`` checks from a thread while the caller blocks."""
    from itrs_ros.tools.bringup import Graph, NodeDied

    monkeypatch.setenv('ROS_DOMAIN_ID', str(domain_id))         # the graph's processes
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')

    path = _params(tmp_path, ['simulator', 'decision'])
    data = yaml.safe_load(path.read_text())
    data['itrs_bringup']['ros__parameters'].update(respawn=['simulator'], respawn_delay=0.2,
                                                   respawn_max_retries=1)
    path.write_text(yaml.safe_dump(data))
    graph = Graph(path, echo=False)
    graph.start_all()
    try:
        graph.wait_ready(60)
        graph.supervise(0.1)
        first = graph.procs['simulator'].pid
        os.kill(first, signal.SIGKILL)
        deadline = time.monotonic() + 30
        while graph.procs['simulator'].pid == first or not graph._ready['simulator'].is_set():
            assert time.monotonic() < deadline and graph.died is None
            time.sleep(0.1)
        graph.check()                                   # nothing to raise: it was respawned
        os.kill(graph.procs['simulator'].pid, signal.SIGKILL)
        deadline = time.monotonic() + 30
        while graph.died is None:
            assert time.monotonic() < deadline
            time.sleep(0.1)
        with pytest.raises(NodeDied, match='after its last respawn'):
            graph.check()                               # the caller hears of it
    finally:
        graph.stop()
