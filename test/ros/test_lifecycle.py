"""
The simulator and the decision node as managed (lifecycle) nodes.

They are driven over their lifecycle services.

These are the services ``ros2 lifecycle`` and a lifecycle manager use: get_state,
change_state, get_available_transitions.
"""

import json
import signal

import pytest
from ros_harness import goal_result, send_goal, train_step, wait_recorded
from test_decision_recorder import trailer_decision_graph

pytestmark = pytest.mark.ros

SYNTHETIC = ['-p', 'backend:=synthetic']


def _state(client, node='/simulator', attempts=6):
    """
    Return the node's lifecycle state; asked again if an answer does not come.

    A request sent as soon as a new node's service shows up can go unanswered while the
    two are still discovering each other (seen once in a CI run: no answer in 30 s).
    GetState changes nothing, so asking again is safe; the transitions are sent after.
    """
    from lifecycle_msgs.srv import GetState
    for attempt in range(attempts):
        try:
            return client.request(GetState, f'{node}/get_state', GetState.Request(),
                                  timeout=5.0).current_state.label
        except AssertionError:
            if attempt == attempts - 1:
                raise


def _change(client, node='/simulator', label='', transition_id=0):
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState
    request = ChangeState.Request(transition=Transition(id=transition_id, label=label))
    return client.request(ChangeState, f'{node}/change_state', request).success


def _simulate(client, state_id=0, action=0, commit=False, node=''):
    from itrs_msgs.srv import Simulate
    return client.request(Simulate, f'{node}/sim/simulate',
                          Simulate.Request(state_id=state_id, action=action, commit=commit))


def _set(client, name, value, node='/simulator'):
    from rcl_interfaces.msg import Parameter
    from rcl_interfaces.srv import SetParameters
    from rclpy.parameter import Parameter as RosParameter
    param = RosParameter(name, value=value).to_parameter_msg()
    answer = client.request(SetParameters, f'{node}/set_parameters',
                            SetParameters.Request(parameters=[Parameter(name=param.name,
                                                                        value=param.value)]))
    return answer.results[0]


def _features(client, state_id, timeout=20.0):
    """Return every Features message a new subscriber gets, once ``state_id``'s is among them."""
    from itrs_msgs.msg import Features
    from itrs_ros.nodes.ros_common import latched_qos
    seen = []
    sub = client.node.create_subscription(Features, 'sim/features', seen.append, latched_qos())
    try:
        assert client.spin_until(lambda: any(m.state_id == state_id for m in seen), timeout), \
            [m.state_id for m in seen]
        return seen
    finally:
        client.node.destroy_subscription(sub)


def test_without_autostart_it_serves_only_once_configured_and_activated(procs, ros_client):
    from lifecycle_msgs.msg import Transition
    from itrs_msgs.msg import Features
    from itrs_ros.nodes.ros_common import latched_qos

    sim = procs.start(['simulator', '--ros-args', *SYNTHETIC, '-p', 'autostart:=false'],
                      name='simulator')
    sim.wait_for('unconfigured: waiting', 60)
    heard = []
    ros_client.node.create_subscription(Features, 'sim/features', heard.append, latched_qos())
    assert _state(ros_client) == 'unconfigured'
    refused = _simulate(ros_client)
    assert not refused.success
    assert refused.message.startswith('simulator inactive') and 'unconfigured' in refused.message

    # a transition that does not start here, by id (rclpy 7.1.5 raised in the service and
    # the process ended) and by label
    assert not _change(ros_client, transition_id=Transition.TRANSITION_ACTIVATE)
    assert not _change(ros_client, label='deactivate')
    assert sim.proc.poll() is None and _state(ros_client) == 'unconfigured'

    assert _change(ros_client, label='configure')
    assert _state(ros_client) == 'inactive'
    refused = _simulate(ros_client)
    assert not refused.success and 'inactive' in refused.message
    ros_client.spin_until(lambda: False, 0.5)
    assert heard == []                                  # nothing published before activate

    assert _change(ros_client, transition_id=Transition.TRANSITION_ACTIVATE)
    assert _state(ros_client) == 'active'
    assert _features(ros_client, 0)[-1].vector            # the state served from now on
    first = _simulate(ros_client)
    assert first.success, first.message
    assert _simulate(ros_client, commit=True).success

    assert _change(ros_client, label='deactivate')
    assert not _simulate(ros_client, state_id=first.next_state_id).success
    assert _change(ros_client, label='shutdown')
    assert _state(ros_client) == 'finalized'
    gone = _simulate(ros_client)
    assert not gone.success and 'finalized' in gone.message
    assert sim.stop(signal.SIGINT) == 0, sim.output()
    assert 'Traceback' not in sim.output()


def test_the_world_parameters_change_only_while_unconfigured(procs, ros_client):
    from itrs_ros.core.synthetic import SyntheticProblem
    import numpy as np

    sim = procs.start(['simulator', '--ros-args', *SYNTHETIC], name='simulator')
    sim.wait_for('ready', 60)
    assert _state(ros_client) == 'active'
    before = np.asarray(_features(ros_client, 0)[-1].vector)

    refused = _set(ros_client, 'seed', 5)
    assert not refused.successful
    assert 'seed' in refused.reason and 'active' in refused.reason
    assert not _set(ros_client, 'autostart', False).successful      # read-only

    assert _change(ros_client, label='deactivate') and _change(ros_client, label='cleanup')
    assert _state(ros_client) == 'unconfigured'
    assert _set(ros_client, 'seed', 5).successful
    # a value configure cannot use: configure fails, says why, and the node stays up
    assert _set(ros_client, 'backend', 'nope').successful
    assert not _change(ros_client, label='configure')
    sim.wait_for('configure failed: backend must be one of', 10)
    assert _state(ros_client) == 'unconfigured'
    assert _set(ros_client, 'backend', 'synthetic').successful

    assert _change(ros_client, label='configure') and _change(ros_client, label='activate')
    problem = SyntheticProblem(seed=5)
    problem.reset(5)
    assert _described(ros_client)['state_id'] == problem.state_id != 0
    # a new subscriber gets seed 5's first state, and nothing of the world before
    history = _features(ros_client, problem.state_id)
    assert [m.state_id for m in history] == [problem.state_id]
    after = np.asarray(history[0].vector)
    assert np.allclose(after, problem.observe(), atol=1e-6)
    assert not np.allclose(after, before)
    assert sim.proc.poll() is None and 'Traceback' not in sim.output()


def test_a_deactivated_simulator_is_set_aside_and_served_again_once_active(
        procs, ros_client, tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus

    # the second simulator's node is renamed: the trainer finds it by its services
    for ns in ('', '/sim_1'):
        remap = ['-r', f'__ns:={ns}', '-r', '__node:=sim_a'] if ns else []
        procs.start(['simulator', '--ros-args', *SYNTHETIC, '-p', 'seed:=2', *remap],
                    name=f'sim{ns.replace("/", "_")}').wait_for('ready', 60)
    # sample_rule 'kept': several trials a state, to spread over the pool
    trainer = procs.start(
        ['trainer', '--ros-args', '-p', f'store_path:={tmp_path / "d.sqlite"}',
         '-p', f'policy_path:={tmp_path / "p.json"}', '-p', 'features_topic:=sim/features',
         '-p', 'binariser:=identity', '-p', 'sample_rule:=kept', '-p', 'simulators:=[/sim_1]',
         '-p', 'set_aside:=30.0'], name='trainer')
    trainer.wait_for('simulator /sim_1 is up', 60)
    trainer.wait_for('simulator /sim_1 is node /sim_1/sim_a: following its transition', 30)
    health = []
    ros_client.node.create_subscription(DiagnosticArray, '/diagnostics', health.append, 10)

    assert _state(ros_client, '/sim_1/sim_a') == 'active'
    assert _state(ros_client) == 'active'
    assert _change(ros_client, '/sim_1/sim_a', label='deactivate')
    answer = train_step(ros_client, 20)
    assert answer.success, answer.message
    served = json.loads(answer.message)['simulators']
    assert served['/sim_1']['served'] == 0 and served['/sim_1']['failures'] >= 1, served
    assert served['/']['served'] == answer.selection_simulations + answer.iterations_done
    assert 'simulator inactive' in trainer.output()

    def set_aside():
        return [s for m in health for s in m.status if s.name == 'trainer: simulator /sim_1'
                and s.level == DiagnosticStatus.WARN and 'simulator inactive' in s.message]
    assert ros_client.spin_until(lambda: bool(set_aside()), 5), [
        (s.name, s.message) for m in health[-2:] for s in m.status]

    # its activation ends the set-aside (30 s) at once
    assert _change(ros_client, '/sim_1/sim_a', label='activate')
    again = train_step(ros_client, 20)
    assert again.success, again.message
    served_again = json.loads(again.message)['simulators']['/sim_1']
    assert served_again['served'] > 0, served_again
    assert trainer.proc.poll() is None and 'Traceback' not in trainer.output()


def test_without_its_primary_simulator_a_step_fails_and_says_why(procs, ros_client, tmp_path):
    procs.start(['simulator', '--ros-args', *SYNTHETIC], name='sim').wait_for('ready', 60)
    trainer = procs.start(
        ['trainer', '--ros-args', '-p', f'store_path:={tmp_path / "d.sqlite"}',
         '-p', f'policy_path:={tmp_path / "p.json"}', '-p', 'features_topic:=sim/features',
         '-p', 'binariser:=identity', '-p', 'set_aside:=1.0'], name='trainer')
    trainer.wait_for('simulator / is up', 60)
    assert train_step(ros_client, 2).success
    # the primary holds the episode: a step waits set_aside for it to come back, then fails
    assert _change(ros_client, label='deactivate')
    failed = train_step(ros_client, 5)
    assert not failed.success and 'simulator inactive' in failed.message, failed.message
    assert trainer.proc.poll() is None and 'Traceback' not in trainer.output()


def test_a_pybullet_trailer_is_released_and_rebuilt_with_new_parameters(procs, ros_client):
    from itrs_msgs.msg import VoxelGrid
    from itrs_msgs.srv import Reset
    from itrs_ros.nodes.ros_common import latched_qos

    sim = procs.start(['simulator', '--ros-args', '-p', 'n_boxes:=40', '-p', 'seed:=1'],
                      name='simulator')
    sim.wait_for('ready', 120)
    assert _state(ros_client) == 'active'
    assert _simulate(ros_client, state_id=_described(ros_client)['state_id']).success
    assert _described(ros_client)['physics_runs'] == 1
    assert _change(ros_client, label='deactivate') and _change(ros_client, label='cleanup')
    assert _set(ros_client, 'n_boxes', 60).successful
    assert _change(ros_client, label='configure') and _change(ros_client, label='activate')
    state_id = _described(ros_client)['state_id']
    grids = []
    sub = ros_client.node.create_subscription(VoxelGrid, 'sim/voxel_grid', grids.append,
                                              latched_qos())
    assert ros_client.spin_until(lambda: bool(grids), 20)
    ros_client.spin_until(lambda: False, 0.5)
    ros_client.node.destroy_subscription(sub)
    assert [g.state_id for g in grids] == [state_id]          # the new world's only
    assert _described(ros_client)['physics_runs'] == 0         # and its own count
    committed = _simulate(ros_client, state_id=state_id, commit=True)
    assert committed.success, committed.message
    assert committed.next_state_id != state_id
    assert _described(ros_client)['physics_runs'] == 1
    reset = ros_client.request(Reset, 'sim/reset', Reset.Request(seed=2))
    assert reset.success and reset.n_boxes == 60, reset
    # a Reset to another box count builds a new world; the node's count goes on
    reset = ros_client.request(Reset, 'sim/reset', Reset.Request(seed=3, n_boxes=50))
    assert reset.success and reset.n_boxes == 50, reset
    assert _described(ros_client)['physics_runs'] == 1
    assert _simulate(ros_client, state_id=reset.state_id).success
    assert _described(ros_client)['physics_runs'] == 2
    assert sim.stop(signal.SIGINT) == 0, sim.output()
    assert 'Traceback' not in sim.output()


def _described(client):
    from std_srvs.srv import Trigger
    return json.loads(client.request(Trigger, 'sim/describe', Trigger.Request()).message)


def test_an_inactive_decision_node_holds_decisions_and_episodes_back(
        procs, ros_client, tmp_path):
    from itrs_msgs.action import Unload
    from itrs_msgs.msg import Decision
    from itrs_msgs.srv import Reset
    from itrs_ros.nodes.ros_common import event_qos
    from std_srvs.srv import Trigger

    decision = trailer_decision_graph(procs, tmp_path, boxes=60)
    decided = []
    ros_client.node.create_subscription(Decision, 'decision/action', decided.append, event_qos())
    assert ros_client.spin_until(lambda: bool(decided), 30)
    assert _state(ros_client, '/decision') == 'active'
    assert _change(ros_client, '/decision', label='deactivate')
    assert _state(ros_client, '/decision') == 'inactive'

    refused = ros_client.request(Trigger, 'decision/run_episode', Trigger.Request())
    assert not refused.success and 'inactive' in refused.message
    assert send_goal(ros_client, Unload, 'decision/unload', Unload.Goal(max_steps=2)) is None
    decision.wait_for('Unload goal rejected: the decision node is inactive', 10)
    state = ros_client.request(Reset, 'sim/reset', Reset.Request(seed=4)).state_id
    ros_client.spin_until(lambda: False, 2.0)            # perception decides... nothing goes out
    assert state not in {d.state_id for d in decided}

    assert _change(ros_client, '/decision', label='activate')
    # activate decides on the state the robot faces now
    assert ros_client.spin_until(lambda: state in {d.state_id for d in decided}, 20)
    episode = ros_client.request(Trigger, 'decision/run_episode', Trigger.Request(), timeout=120)
    assert episode.success, episode.message

    # the policy file is read at configure: another one after cleanup, none at all here
    assert _change(ros_client, '/decision', label='deactivate')
    assert _change(ros_client, '/decision', label='cleanup')
    assert _set(ros_client, 'policy_path', str(tmp_path / 'none.json'), '/decision').successful
    assert _change(ros_client, '/decision', label='configure')
    assert _change(ros_client, '/decision', label='activate')
    none = ros_client.request(Trigger, 'decision/run_episode', Trigger.Request())
    assert not none.success and none.message == 'no policy loaded'
    assert decision.proc.poll() is None and 'Traceback' not in decision.output()


def test_deactivating_during_an_unload_goal_ends_it_after_the_current_action(
        procs, ros_client, tmp_path):
    from action_msgs.msg import GoalStatus
    from itrs_msgs.action import Unload

    decision = trailer_decision_graph(procs, tmp_path, boxes=60)
    assert _state(ros_client, '/decision') == 'active'
    feedback = []
    handle = send_goal(ros_client, Unload, 'decision/unload', Unload.Goal(max_steps=0), feedback)
    assert handle is not None
    assert ros_client.spin_until(lambda: len(feedback) >= 1, 120), decision.output()[-2000:]
    assert _change(ros_client, '/decision', label='deactivate')
    status, result = goal_result(ros_client, handle, 120)
    assert status == GoalStatus.STATUS_ABORTED and not result.success
    assert 'deactivated' in result.message and not result.trailer_empty
    assert 1 <= result.steps < 200
    summary = json.loads(result.message[result.message.index('{'):])
    assert summary['deactivated'] and not summary['cancelled']
    ros_client.spin_until(lambda: len(feedback) >= result.steps, 10)   # a separate topic
    assert summary['steps'] == result.steps == feedback[-1].steps

    assert _change(ros_client, '/decision', label='activate')
    status, again = goal_result(ros_client, send_goal(
        ros_client, Unload, 'decision/unload', Unload.Goal(max_steps=1)), 120)
    assert status == GoalStatus.STATUS_SUCCEEDED and again.steps == 1, again.message
    assert decision.proc.poll() is None and 'Traceback' not in decision.output()


def test_a_trainer_deactivated_mid_goal_stops_there_and_resumes_after_a_reconfigure(
        procs, ros_client, tmp_path):
    from action_msgs.msg import GoalStatus
    from itrs_msgs.action import Train
    from std_srvs.srv import Trigger

    procs.start(['simulator', '--ros-args', *SYNTHETIC], name='sim').wait_for('ready', 60)
    trainer = procs.start(
        ['trainer', '--ros-args', '-p', f'store_path:={tmp_path / "d.sqlite"}',
         '-p', f'policy_path:={tmp_path / "p.json"}', '-p', 'features_topic:=sim/features',
         '-p', 'binariser:=identity'], name='trainer')
    trainer.wait_for('ready', 60)

    def status():
        return json.loads(ros_client.request(Trigger, 'itrs/status', Trigger.Request()).message)

    assert _state(ros_client, '/trainer') == 'active'
    feedback = []
    handle = send_goal(ros_client, Train, 'itrs/train', Train.Goal(iterations=1000), feedback)
    assert ros_client.spin_until(lambda: len(feedback) >= 5, 60)
    assert _change(ros_client, '/trainer', label='deactivate')
    state, result = goal_result(ros_client, handle, 60)
    assert state == GoalStatus.STATUS_ABORTED and not result.success
    assert 'deactivated' in result.message and 5 <= result.iterations_done < 1000
    done = result.iterations_done
    stored = status()
    assert stored['lifecycle'] == 'inactive' and stored['t'] == done
    refused = train_step(ros_client, 1)
    assert not refused.success and 'inactive' in refused.message

    assert _change(ros_client, '/trainer', label='cleanup')
    gone = ros_client.request(Trigger, 'itrs/status', Trigger.Request())
    assert not gone.success and 'unconfigured' in gone.message
    assert _set(ros_client, 'max_iterations_per_step', 50, '/trainer').successful
    assert _change(ros_client, '/trainer', label='configure')
    assert _change(ros_client, '/trainer', label='activate')
    assert status()['outcomes'] == stored['outcomes']          # the same store, reopened
    over = train_step(ros_client, 51)
    assert not over.success and '[1, 50]' in over.message       # the new limit
    step = train_step(ros_client, 5)
    assert step.success, step.message
    assert json.loads(step.message)['t'] == done + 5            # resumed where it stopped
    assert trainer.proc.poll() is None and 'Traceback' not in trainer.output()


def test_the_recorder_keeps_the_transitions_in_the_bag(procs, ros_client, tmp_path):
    from std_srvs.srv import Trigger
    from test_decision_recorder import _assert_foxglove_decodes
    from itrs_ros.tools.bag import read_messages

    procs.start(['simulator', '--ros-args', *SYNTHETIC], name='sim').wait_for('ready', 60)
    bag = tmp_path / 'bag'
    recorder = procs.start(['episode_recorder', '--ros-args', '-p', f'bag_path:={bag}', '-p',
                            'topics:=[/sim/features, /simulator/transition_event]'],
                           name='recorder')
    recorder.wait_for('first message on /sim/features', 60)
    # the events are volatile: the recorder must have matched their publisher first
    assert ros_client.spin_until(lambda: ros_client.node.count_subscribers(
        '/simulator/transition_event') >= 1, 30)
    assert _state(ros_client) == 'active'
    for label in ('deactivate', 'activate'):
        assert _change(ros_client, label=label)
    wait_recorded(ros_client, {'/simulator/transition_event': 4}, 30)
    assert ros_client.request(Trigger, 'recorder/stop', Trigger.Request()).success
    events = [m for _, _, m in read_messages(bag, ['/simulator/transition_event'])]
    assert [(e.start_state.label, e.goal_state.label) for e in events] == [
        ('active', 'deactivating'), ('deactivating', 'inactive'),
        ('inactive', 'activating'), ('activating', 'active')]
    by_topic = {}
    for topic, _, msg in read_messages(bag):
        by_topic.setdefault(topic, []).append(msg)
    _assert_foxglove_decodes(bag, by_topic)


def test_a_trainer_refuses_cleanup_while_its_step_waits_on_the_simulator(
        procs, ros_client, tmp_path):
    from action_msgs.msg import GoalStatus
    from itrs_msgs.action import Train

    sim = procs.start(['simulator', '--ros-args', *SYNTHETIC], name='sim')
    sim.wait_for('ready', 60)
    trainer = procs.start(
        ['trainer', '--ros-args', '-p', f'store_path:={tmp_path / "d.sqlite"}',
         '-p', f'policy_path:={tmp_path / "p.json"}', '-p', 'features_topic:=sim/features',
         '-p', 'binariser:=identity', '-p', 'simulate_timeout:=60.0'], name='trainer')
    trainer.wait_for('ready', 60)
    assert _state(ros_client, '/trainer') == 'active'
    feedback = []
    handle = send_goal(ros_client, Train, 'itrs/train', Train.Goal(iterations=1000), feedback)
    assert ros_client.spin_until(lambda: len(feedback) >= 3, 60)
    sim.send_signal(signal.SIGSTOP)              # the step's next Simulate call waits
    try:
        ros_client.spin_until(lambda: False, 0.5)
        assert _change(ros_client, '/trainer', label='deactivate')
        assert not _change(ros_client, '/trainer', label='cleanup')   # the store is in use
        trainer.wait_for('cleanup refused: a train step is still running', 10)
        assert _state(ros_client, '/trainer') == 'inactive'
    finally:
        sim.send_signal(signal.SIGCONT)
    state, result = goal_result(ros_client, handle, 60)
    assert state == GoalStatus.STATUS_ABORTED and 'deactivated' in result.message
    assert _change(ros_client, '/trainer', label='cleanup')            # now it may
    assert _state(ros_client, '/trainer') == 'unconfigured'
    assert trainer.proc.poll() is None and 'Traceback' not in trainer.output()


def test_the_recorder_pauses_while_inactive_and_records_each_configure_into_a_new_bag(
        procs, ros_client, tmp_path):
    from std_srvs.srv import Trigger
    from itrs_ros.tools.bag import read_messages

    procs.start(['simulator', '--ros-args', *SYNTHETIC], name='sim').wait_for('ready', 60)
    first, second = tmp_path / 'first', tmp_path / 'second'
    recorder = procs.start(['episode_recorder', '--ros-args', '-p', f'bag_path:={first}',
                            '-p', 'topics:=[/sim/features]'], name='recorder')
    recorder.wait_for('ready', 60)
    node = '/episode_recorder'
    assert _state(ros_client, node) == 'active'
    wait_recorded(ros_client, {'/sim/features': 1}, 30)

    def status():
        return json.loads(ros_client.request(Trigger, 'recorder/status',
                                             Trigger.Request()).message)

    def commit(state_id):
        answer = _simulate(ros_client, state_id=state_id, commit=True)
        assert answer.success, answer.message
        return answer.next_state_id

    assert _change(ros_client, node, label='deactivate')
    paused_state = commit(0)
    ros_client.spin_until(lambda: False, 1.0)
    assert status()['counts'] == {'/sim/features': 1} and status()['state'] == 'inactive'
    assert _change(ros_client, node, label='activate')
    live_state = commit(paused_state)
    wait_recorded(ros_client, {'/sim/features': 2}, 30)

    # a bag_path is read at configure: refused while configured, taken after cleanup
    assert not _set(ros_client, 'bag_path', str(second), node).successful
    assert _change(ros_client, node, label='deactivate')
    assert _change(ros_client, node, label='cleanup')
    closed = status()
    assert closed['closed'] and closed['state'] == 'unconfigured'
    assert (first / 'metadata.yaml').exists()
    assert [m.state_id for _, _, m in read_messages(first)] == [0, live_state]
    assert _set(ros_client, 'bag_path', str(second), node).successful
    assert _change(ros_client, node, label='configure')
    # the topic's latched history comes as soon as the new subscription matches (about
    # 0.5 s here), before activate: it is held, and written at activate
    ros_client.spin_until(lambda: False, 2.0)
    assert status()['counts'] == {}
    assert _change(ros_client, node, label='activate')
    wait_recorded(ros_client, {'/sim/features': 1}, 30)
    assert status()['bag'] == str(second)
    assert recorder.stop(signal.SIGINT) == 0, recorder.output()
    recorded = [m.state_id for _, _, m in read_messages(second)]
    assert recorded[-1] == live_state and paused_state in recorded, recorded


def test_a_pybullet_simulator_says_on_diagnostics_what_it_runs_and_how_many_runs_it_made(
        procs, ros_client):
    from diagnostic_msgs.msg import DiagnosticStatus
    from ros_harness import status_values as values, statuses

    sim = procs.start(['simulator', '--ros-args', '-p', 'n_boxes:=30', '-p', 'seed:=2',
                       '-r', '__ns:=/sim_7'], name='simulator')
    sim.wait_for('ready', 120)
    mine = statuses(ros_client, 'sim_7/simulator: physics')
    assert ros_client.spin_until(lambda: bool(mine), 10)
    idle = mine[-1]
    assert (idle.level, idle.message, idle.hardware_id) == (DiagnosticStatus.OK, 'idle', 'trailer')
    assert values(idle)['physics_runs'] == '0' and values(idle)['run_seconds_last'] == 'none'
    state = int(values(idle)['state_id'])
    assert _simulate(ros_client, state, action=1, node='/sim_7').success
    assert ros_client.spin_until(lambda: values(mine[-1])['physics_runs'] == '1', 10)
    # published as the run started, though the node's one thread was inside it
    started = [k for k, s in enumerate(mine)
               if s.message.startswith(f'trying sweep on state {state} since ')]
    assert started and values(mine[started[0]])['physics_runs'] == '0', [
        s.message for s in mine]
    done = values(mine[-1])
    assert (done['served'], done['failed']) == ('1', '0') and float(done['run_seconds_last']) > 0

    # a trial it holds is not run again; a state it does not know is a failed request
    assert _simulate(ros_client, state, action=1, node='/sim_7').success
    assert not _simulate(ros_client, state + 1, action=0, node='/sim_7').success
    assert ros_client.spin_until(lambda: values(mine[-1])['failed'] == '1', 10)
    after = values(mine[-1])
    assert (after['physics_runs'], after['served']) == ('1', '2'), after
    # a commit says so; this one reuses the trial, so the count stays
    mine.clear()
    assert _simulate(ros_client, state, action=1, commit=True, node='/sim_7').success
    assert ros_client.spin_until(lambda: values(mine[-1])['served'] == '3', 10)
    assert any(s.message.startswith(f'committing sweep on state {state} since ') for s in mine)
    assert values(mine[-1])['physics_runs'] == '1'

    assert _change(ros_client, '/sim_7/simulator', label='deactivate')
    assert ros_client.spin_until(lambda: mine[-1].message == 'inactive', 10)
    assert mine[-1].level == DiagnosticStatus.WARN
    assert sim.stop(signal.SIGINT) == 0, sim.output()
    assert 'Traceback' not in sim.output()
