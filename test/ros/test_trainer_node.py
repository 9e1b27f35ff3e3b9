"""The trainer node over a simulator node (synthetic backend), real DDS, real SQLite."""

import json
import signal

from itrs_ros.core.store import Store
import pytest
from ros_harness import (fresh_client, goal_result as _goal_result, train_goal as _train_goal,
                         train_step as _train)

pytestmark = pytest.mark.ros

ACTIONS = ['-p', 'actions:=[action_0, action_1, action_2]']
LEARNER = ['-p', 'features_topic:=sim/features', '-p', 'binariser:=identity',
           '-p', 'epsilon:=0.35', '-p', 'delta:=0.05', '-p', 'max_depth:=2',
           '-p', 'lam:=0.005', '-p', 'simulate_timeout:=20.0']


def _command(tmp_path, *extra):
    return ['trainer', '--ros-args', '-p', f'store_path:={tmp_path / "store.sqlite"}',
            '-p', f'policy_path:={tmp_path / "policy.json"}', *LEARNER, *extra]


def _start(procs, tmp_path, name='trainer', extra=()):
    proc = procs.start(_command(tmp_path, *ACTIONS, *extra), name=name)
    proc.wait_for('ready', 60)
    return proc


def _sim(procs, name='sim'):
    proc = procs.start(['simulator', '--ros-args', '-p', 'backend:=synthetic', '-p', 'seed:=2'],
                       name=name)
    proc.wait_for('ready', 60)
    return proc


def test_train_step_counts_store_and_policy(procs, ros_client, tmp_path):
    from std_msgs.msg import String

    from itrs_msgs.msg import Outcome
    from itrs_ros.nodes.ros_common import event_qos, latched_qos

    _sim(procs)
    _start(procs, tmp_path)
    announced, outcomes = [], []
    ros_client.node.create_subscription(String, 'itrs/policy_updated', announced.append,
                                        latched_qos())
    ros_client.node.create_subscription(Outcome, 'itrs/outcomes', outcomes.append, event_qos())
    first = _train(ros_client, 12)
    assert first.success, first.message
    n = 3
    assert first.iterations_done == 12
    # every visited state: each action either simulated as a candidate or rejected
    assert first.selection_simulations + first.rejected_actions == n * first.iterations_done
    assert first.transition_simulations <= first.iterations_done
    with Store(tmp_path / 'store.sqlite', readonly=True) as store:
        stored = store.count_outcomes()
        assert stored == first.selection_simulations + first.transition_simulations
        assert store.n_states() == 12
    assert first.dataset_size == stored
    assert (tmp_path / 'policy.json').is_file() and first.policy_path.endswith('policy.json')
    assert ros_client.spin_until(lambda: bool(announced), 20)
    assert ros_client.spin_until(lambda: len(outcomes) == stored, 20), (len(outcomes), stored)
    assert all(len(o.features) == 50 for o in outcomes)

    second = _train(ros_client, 30)
    assert second.success, second.message
    with Store(tmp_path / 'store.sqlite', readonly=True) as store:
        runs = second.selection_simulations + second.transition_simulations
        assert store.count_outcomes() == stored + runs
    assert second.selection_simulations + second.rejected_actions == n * second.iterations_done
    totals = json.loads(second.message)['totals']
    assert totals['iterations'] == 12 + second.iterations_done

    # the decision node loads the announced policy
    decision = procs.start(['decision', '--ros-args',
                            '-p', f'policy_path:={tmp_path / "nothing.json"}',
                            '-p', 'features_topic:=sim/features'], name='decision')
    decision.wait_for(r'policy [0-9a-f]+ loaded', 60)


def test_a_finished_run_publishes_a_tree_searched_on_all_its_data(procs, ros_client, tmp_path):
    # retrain_growth 10: after the first full retrain the loop only refits leaves, so
    # only the search at the end makes the published tree a proven-optimal one on D.
    _sim(procs)
    _start(procs, tmp_path, extra=['-p', 'budget:=40', '-p', 'retrain_growth:=10.0'])
    answer = _train(ros_client, 200)
    assert answer.success, answer.message
    assert json.loads(answer.message)['stopped'] == 'budget'
    policy = json.loads((tmp_path / 'policy.json').read_text())
    with Store(tmp_path / 'store.sqlite', readonly=True) as store:
        assert policy['tree']['optimal'] and policy['tree']['n_samples'] == store.n_states()
    assert answer.leaves >= 1


def test_bad_train_step_requests_are_refused_and_the_node_goes_on(procs, ros_client, tmp_path):
    _sim(procs)
    trainer = _start(procs, tmp_path, extra=['-p', 'max_iterations_per_step:=50'])
    zero = _train(ros_client, 0)
    assert not zero.success and 'iterations must be in [1, 50]' in zero.message
    absurd = _train(ros_client, 10**9)
    assert not absurd.success
    good = _train(ros_client, 2)
    assert good.success and good.iterations_done == 2
    assert trainer.proc.poll() is None and 'Traceback' not in trainer.output()


def test_train_goal_reports_each_iteration_and_stops_when_cancelled(procs, ros_client,
                                                                    tmp_path):
    from action_msgs.msg import GoalStatus

    from itrs_ros.core.policy import Policy

    _sim(procs)
    trainer = _start(procs, tmp_path)
    feedback = []
    handle = _train_goal(ros_client, 1000, feedback)
    assert handle is not None
    assert ros_client.spin_until(lambda: len(feedback) >= 10, 60), len(feedback)
    cancel = handle.cancel_goal_async()
    assert ros_client.spin_until(cancel.done, 30)
    assert len(cancel.result().goals_canceling) == 1
    status, result = _goal_result(ros_client, handle)
    assert status == GoalStatus.STATUS_CANCELED and result.success, result.message
    assert json.loads(result.message)['stopped'] == 'cancelled'
    # it stopped between iterations, soon after the request; every iteration reported
    assert 10 <= result.iterations_done < 1000
    ros_client.spin_until(lambda: len(feedback) >= result.iterations_done, 10)
    assert [f.iterations_done for f in feedback] == list(range(1, result.iterations_done + 1))
    assert all(f.iterations_requested == 1000 for f in feedback)
    last = feedback[-1]
    assert (last.selection_simulations, last.transition_simulations, last.dataset_size) == (
        result.selection_simulations, result.transition_simulations, result.dataset_size)
    runs = [f.selection_simulations + f.transition_simulations for f in feedback]
    assert runs == sorted(runs) and runs[-1] == result.dataset_size
    with Store(tmp_path / 'store.sqlite', readonly=True) as store:
        assert store.count_outcomes() == result.dataset_size     # kept what it simulated
        assert store.get_meta('itrs.t') == result.iterations_done
    assert Policy.load(tmp_path / 'policy.json').t == result.iterations_done

    # the trainer is free again: the next goal and a TrainStep go on from there
    status, after = _goal_result(ros_client, _train_goal(ros_client, 3))
    assert status == GoalStatus.STATUS_SUCCEEDED and after.iterations_done == 3
    step = _train(ros_client, 2)
    assert step.success and json.loads(step.message)['t'] == result.iterations_done + 5
    assert trainer.proc.poll() is None and 'Traceback' not in trainer.output()


def test_train_goals_out_of_range_or_during_a_step_are_rejected(procs, ros_client, tmp_path):
    from std_srvs.srv import Trigger

    from itrs_msgs.srv import TrainStep

    _sim(procs)
    trainer = _start(procs, tmp_path)              # max_iterations_per_step 1000
    assert _train_goal(ros_client, 0) is None
    assert _train_goal(ros_client, 1001) is None
    client = ros_client.node.create_client(TrainStep, 'itrs/train_step')
    ros_client.wait_for_service(client)
    step = client.call_async(TrainStep.Request(iterations=1000))
    status = {'busy': False}
    for _ in range(100):
        status = json.loads(ros_client.request(Trigger, 'itrs/status', Trigger.Request()).message)
        if status['busy'] or step.done():
            break
    assert status['busy'], 'the step never showed as running'
    assert status['step']['iterations_requested'] == 1000
    assert 0 <= status['step']['iterations_done'] < 1000
    assert _train_goal(ros_client, 5) is None
    trainer.wait_for('Train goal rejected: a train step is running', 10)
    assert ros_client.spin_until(step.done, 120) and step.result().success
    after = json.loads(ros_client.request(Trigger, 'itrs/status', Trigger.Request()).message)
    assert not after['busy'] and after['step'] is None
    assert after['t'] == json.loads(step.result().message)['t']
    assert trainer.output().count('Train goal rejected') == 3
    assert trainer.proc.poll() is None and 'Traceback' not in trainer.output()


def test_diagnostics_report_each_simulator_and_the_training(procs, ros_client, tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus

    _sim(procs)                                      # '/' serves; '/sim_1' never comes
    trainer = _start(procs, tmp_path, extra=['-p', 'simulators:=[/sim_1]'])
    seen = []
    ros_client.node.create_subscription(DiagnosticArray, '/diagnostics', seen.append, 10)

    def latest(pred):
        """Return the trainer's newest statuses that ``pred`` takes (the simulator has its own)."""
        for msg in reversed(seen):
            by_name = {s.name: s for s in msg.status}
            if 'trainer: training' in by_name and pred(by_name):
                return by_name
        return None

    def up(by_name):
        return by_name.get('trainer: simulator /', DiagnosticStatus()).level == \
            DiagnosticStatus.OK
    assert ros_client.spin_until(lambda: latest(up) is not None, 20), (
        [(st.name, st.level, st.message) for st in seen[-1].status] if seen else 'none',
        trainer.output()[-3000:])
    status = latest(up)
    assert status['trainer: simulator /sim_1'].level == DiagnosticStatus.ERROR
    assert status['trainer: training'].message == 'idle'
    answer = _train(ros_client, 4)
    assert answer.success, answer.message

    def trained(by_name):
        values = {v.key: v.value for v in by_name['trainer: training'].values}
        return values.get('outcomes') == str(answer.dataset_size)
    assert ros_client.spin_until(lambda: latest(trained) is not None, 20)
    status = latest(trained)
    served = {v.key: v.value for v in status['trainer: simulator /'].values}['served']
    assert int(served) >= answer.selection_simulations + answer.transition_simulations
    values = {v.key: v.value for v in status['trainer: training'].values}
    assert values['t'] == '4' and int(values['physics_runs']) == answer.dataset_size


def test_a_simulator_served_twice_refuses_steps_until_one_server_is_left(procs, ros_client,
                                                                         tmp_path):
    _sim(procs, 'sim_a')
    second = _sim(procs, 'sim_b')                    # the same node, namespace and services
    trainer = _start(procs, tmp_path, extra=['-p', 'duplicate_grace:=1.0'])
    trainer.wait_for(r'\[ERROR\].*2 nodes serve sim/simulate', 30)
    answer = _train(ros_client, 2)
    assert not answer.success and answer.dataset_size == 0
    assert '2 nodes serve sim/simulate' in answer.message
    assert 'stop all but one' in answer.message
    assert second.stop() == 0
    trainer.wait_for('sim/simulate has one server again', 30)
    answer = _train(ros_client, 2)
    assert answer.success and answer.iterations_done == 2, answer.message
    assert Store(tmp_path / 'store.sqlite').count_outcomes() == answer.dataset_size


def test_a_store_that_cannot_grow_fails_the_step_and_the_next_one_goes_on(procs, ros_client,
                                                                          tmp_path):
    """A real write failure: the trainer's file size limit (ulimit -S -f) is 256 KB."""
    import shlex
    import subprocess

    _sim(procs)
    command = ' '.join(shlex.quote(a) for a in _command(tmp_path, *ACTIONS))
    trainer = procs.start(['bash', '-c', f'ulimit -S -f 256; exec {command}'], name='trainer')
    trainer.wait_for('ready', 60)
    first = _train(ros_client, 2)
    assert first.success, first.message
    failed = _train(ros_client, 200)
    assert not failed.success, failed.message
    assert 'the store could not be written' in failed.message
    assert 'what the store held before is kept' in failed.message
    assert trainer.proc.poll() is None and 'Traceback' not in trainer.output()
    with Store(tmp_path / 'store.sqlite', readonly=True) as store:
        kept, t_kept = store.count_outcomes(), store.get_meta('itrs.t')
    assert first.dataset_size < kept

    # room again: the next step goes on from what was stored
    subprocess.run(['prlimit', f'--pid={trainer.pid}', '--fsize=unlimited'], check=True,
                   timeout=30)
    more = _train(ros_client, 3)
    assert more.success and more.iterations_done == 3, more.message
    runs = more.selection_simulations + more.transition_simulations
    assert more.dataset_size == kept + runs
    with Store(tmp_path / 'store.sqlite', readonly=True) as store:
        assert store.count_outcomes() == kept + runs
        assert store.get_meta('itrs.t') == t_kept + 3


def test_train_step_without_a_simulator_fails_cleanly(procs, ros_client, tmp_path):
    from action_msgs.msg import GoalStatus

    trainer = _start(procs, tmp_path, extra=['-p', 'simulate_timeout:=1.0', '-p', 'retries:=1'])
    answer = _train(ros_client, 1, timeout=120)
    assert not answer.success and 'failed' in answer.message
    status, result = _goal_result(ros_client, _train_goal(ros_client, 1))
    assert status == GoalStatus.STATUS_ABORTED and not result.success
    assert 'train step failed' in result.message
    assert trainer.proc.poll() is None and 'Traceback' not in trainer.output()


def test_trainer_killed_mid_step_resumes_from_its_store_losing_nothing(procs, ros_client,
                                                                       tmp_path):
    import json

    from itrs_msgs.msg import Outcome
    from itrs_ros.nodes.ros_common import event_qos

    sim = _sim(procs)
    trainer = _start(procs, tmp_path)
    seen = []
    ros_client.node.create_subscription(Outcome, 'itrs/outcomes', seen.append, event_qos())
    from itrs_msgs.srv import TrainStep
    client = ros_client.node.create_client(TrainStep, 'itrs/train_step')
    ros_client.wait_for_service(client)
    future = client.call_async(TrainStep.Request(iterations=400))
    assert ros_client.spin_until(lambda: len(seen) >= 40, 120), len(seen)
    trainer.send_signal(signal.SIGKILL)
    trainer.wait(timeout=20)
    ros_client.spin_until(lambda: False, 0.5)
    acknowledged = {(o.state_id, o.action, o.committed, round(o.reward, 6)) for o in seen}
    with Store(tmp_path / 'store.sqlite', readonly=True) as store:
        rows = store.outcomes()
        before = len(rows)
        stored = {(r.outcome.state_id, r.outcome.action, r.outcome.committed,
                   round(r.outcome.reward, 6)) for r in rows}
        t_before = store.get_meta('itrs.t')
        state = store.get_meta('itrs.state_id')
        assert json.loads(store.get_meta('itrs.state_spec'))['state_id'] == state
    assert acknowledged <= stored           # every published outcome was on disk first
    assert not future.done()

    # the simulator went too: the new one knows only its first state, and rebuilds the
    # stored one from the spec the store kept
    assert sim.stop(signal.SIGKILL) == -signal.SIGKILL
    _sim(procs, name='sim2')
    restarted = _start(procs, tmp_path, name='trainer2')
    restarted.wait_for(f'holds {before} outcomes', 10)
    # a fresh client: no ghost of the killed trainer
    with fresh_client(procs.domain_id, 'after_restart') as fresh:
        resumed = _train(fresh, 5)
        # a subscriber that comes late gets every stored outcome, the dead process's too
        late = []
        fresh.node.create_subscription(Outcome, 'itrs/outcomes', late.append, event_qos())
        runs = resumed.selection_simulations + resumed.transition_simulations
        assert fresh.spin_until(lambda: len(late) >= before + runs, 20), (len(late), before)
        fresh.spin_until(lambda: False, 0.5)
    assert resumed.success, resumed.message
    with Store(tmp_path / 'store.sqlite', readonly=True) as store:
        rows = store.outcomes()
        assert len(rows) == before + runs
        assert [(o.state_id, o.action) for o in late] == \
            [(r.outcome.state_id, r.outcome.action) for r in rows]
        keys = [(r.outcome.state_id, r.outcome.action, r.kind) for r in rows
                if r.kind == 'selection']
        assert len(keys) == len(set(keys))      # nothing simulated twice on the same state
        assert store.get_meta('itrs.t') == t_before + resumed.iterations_done


def test_status_and_reset_dataset(procs, ros_client, tmp_path):
    from std_srvs.srv import Trigger

    _sim(procs)
    _start(procs, tmp_path)
    assert _train(ros_client, 4).success
    status = ros_client.node.create_client(Trigger, 'itrs/status')
    before = json.loads(ros_client.call(status, Trigger.Request()).message)
    assert before['outcomes'] > 0 and before['t'] == 4 and before['simulators']['/']['served'] > 0
    reset = ros_client.node.create_client(Trigger, 'itrs/reset_dataset')
    assert ros_client.call(reset, Trigger.Request()).success
    after = json.loads(ros_client.call(status, Trigger.Request()).message)
    assert after['outcomes'] == 0 and after['states'] == 0
    with Store(tmp_path / 'store.sqlite', readonly=True) as store:
        assert store.count_outcomes() == 0
    again = _train(ros_client, 2)
    assert again.success
    assert again.dataset_size == again.selection_simulations + again.transition_simulations


def test_action_set_mismatch_is_refused_and_nothing_is_stored(procs, ros_client, tmp_path):
    _sim(procs)
    trainer = procs.start(_command(tmp_path, '-p', 'actions:=[pick, sweep, wait]'),
                          name='trainer')
    trainer.wait_for('ready', 60)
    answer = _train(ros_client, 3)
    assert not answer.success and 'action set mismatch' in answer.message, answer.message
    assert "['action_0', 'action_1', 'action_2']" in answer.message
    with Store(tmp_path / 'store.sqlite', readonly=True) as store:
        assert store.count_outcomes() == 0
    assert trainer.proc.poll() is None


def test_action_set_is_taken_from_the_simulator_when_not_configured(procs, ros_client, tmp_path):
    from itrs_msgs.msg import Outcome
    from itrs_ros.nodes.ros_common import event_qos

    _sim(procs)
    procs.start(_command(tmp_path), name='trainer').wait_for('ready', 60)
    outcomes = []
    ros_client.node.create_subscription(Outcome, 'itrs/outcomes', outcomes.append, event_qos())
    answer = _train(ros_client, 3)
    assert answer.success, answer.message
    assert ros_client.spin_until(lambda: len(outcomes) == answer.dataset_size, 20)
    assert {o.action_name for o in outcomes} <= {'action_0', 'action_1', 'action_2'}
    policy = json.loads((tmp_path / 'policy.json').read_text())
    assert policy['action_names'] == ['action_0', 'action_1', 'action_2']


def test_config_parameters_are_the_config_settings(procs, tmp_path):
    import dataclasses

    from itrs_ros.core.itrs import ITRSConfig

    out = procs.start(['trainer', '--help'], name='help')
    assert out.proc.wait(60) == 0
    listed = {line.split()[0] for line in out.output().splitlines() if line.startswith('  ')}
    settings = {f.name for f in dataclasses.fields(ITRSConfig) if f.default is not None}
    assert settings <= listed, settings - listed
    # a value outside the setting's declared range is refused at start, not trained with
    bad = procs.start(['trainer', '--ros-args', '-p', f'store_path:={tmp_path / "s.sqlite"}',
                       '-p', 'm:=0'], name='bad')
    assert bad.proc.wait(60) != 0
    assert 'parameter m:' in bad.output() and 'out of range' in bad.output()
    assert 'Traceback' not in bad.output()
