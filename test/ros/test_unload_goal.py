"""The decision node's Unload action on the PyBullet trailer: feedback, cancel, refusals."""

import json

import pytest
from ros_harness import goal_result, send_goal
from test_decision_recorder import trailer_decision_graph

pytestmark = pytest.mark.ros


def _unload(ros_client, max_steps, feedback=None):
    from itrs_msgs.action import Unload
    return send_goal(ros_client, Unload, 'decision/unload', Unload.Goal(max_steps=max_steps),
                     feedback)


def test_unload_reports_each_action_and_stops_when_cancelled(procs, ros_client, tmp_path):
    from action_msgs.msg import GoalStatus

    from itrs_msgs.msg import Decision
    from itrs_ros.nodes.ros_common import event_qos

    decision = trailer_decision_graph(procs, tmp_path)
    decided = []
    ros_client.node.create_subscription(Decision, 'decision/action', decided.append, event_qos())
    feedback = []
    status, result = goal_result(ros_client, _unload(ros_client, 3, feedback), 180)
    assert status == GoalStatus.STATUS_SUCCEEDED and result.success, result.message
    summary = json.loads(result.message)
    assert result.steps == summary['steps'] == 3 and not summary['cancelled']
    ros_client.spin_until(lambda: len(feedback) >= 3, 10)
    assert [f.steps for f in feedback] == [1, 2, 3]
    assert len({f.state_id for f in feedback}) == 3            # one action per state
    assert feedback[-1].boxes_unloaded == result.boxes_unloaded == summary['boxes_unloaded']
    assert [f.boxes_unloaded for f in feedback] == sorted(f.boxes_unloaded for f in feedback)
    assert sorted(summary['actions'].items()) == sorted(
        (a, sum(f.action_name == a for f in feedback)) for a in {f.action_name for f in feedback})
    # each committed action is the policy's decision on that state
    ros_client.spin_until(
        lambda: {f.state_id for f in feedback} <= {d.state_id for d in decided}, 20)
    by_state = {d.state_id: d.action_name for d in decided}
    assert all(by_state[f.state_id] == f.action_name for f in feedback)

    from ros_harness import statuses
    health = statuses(ros_client, 'decision: policy')
    feedback.clear()
    handle = _unload(ros_client, 0, feedback)                   # 0: max_episode_steps, 200
    assert handle is not None
    assert ros_client.spin_until(lambda: len(feedback) >= 2, 120), decision.output()[-2000:]
    # the node's status says an episode runs, and how far it is
    assert ros_client.spin_until(lambda: any(
        s.message.startswith('episode running: ')
        and s.message.endswith(' of at most 200 actions committed') for s in health), 15), [
        s.message for s in health[-3:]]
    assert _unload(ros_client, 5) is None                       # one episode at a time
    decision.wait_for('Unload goal rejected: an episode is running', 10)
    cancel = handle.cancel_goal_async()
    assert ros_client.spin_until(cancel.done, 30)
    status, result = goal_result(ros_client, handle, 120)
    assert status == GoalStatus.STATUS_CANCELED and result.success, result.message
    summary = json.loads(result.message)
    assert summary['cancelled'] and 2 <= result.steps < 200 and not result.trailer_empty
    health.clear()
    assert ros_client.spin_until(
        lambda: bool(health) and health[-1].message.startswith('deciding with policy '), 10), [
        s.message for s in health[-3:]]
    assert decision.proc.poll() is None and 'Traceback' not in decision.output()


def test_unload_goals_are_refused_with_the_reason(procs, ros_client, tmp_path):
    decision = procs.start(['decision', '--ros-args',
                            '-p', f'policy_path:={tmp_path / "missing.json"}'], name='decision')
    decision.wait_for('ready', 60)
    assert _unload(ros_client, 100001) is None
    decision.wait_for('Unload goal rejected: max_steps must be at most 100000, got 100001', 10)
    assert _unload(ros_client, 5) is None
    decision.wait_for('Unload goal rejected: no policy loaded', 10)
    assert decision.proc.poll() is None and 'Traceback' not in decision.output()
