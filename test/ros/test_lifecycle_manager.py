"""
The lifecycle manager over real managed nodes, each in its own process.

The nodes start with ``autostart:=false``; the manager brings them up and down in
order, refuses what it cannot do with the reason, and reports transitions it did not
send and nodes that go away.
"""

import bisect
import json
from pathlib import Path
import signal
import sys

import pytest
from ros_harness import train_step
from test_lifecycle import _change, _set, _state

pytestmark = pytest.mark.ros

MANAGED = ['-p', 'autostart:=false']
NODES = ['/simulator', '/trainer', '/decision']


def _graph(procs, tmp_path, simulator=('-p', 'backend:=synthetic')):
    sim = procs.start(['simulator', '--ros-args', *simulator, *MANAGED], name='simulator')
    trainer = procs.start(
        ['trainer', '--ros-args', '-p', f'store_path:={tmp_path / "d.sqlite"}',
         '-p', f'policy_path:={tmp_path / "p.json"}', '-p', 'features_topic:=sim/features',
         '-p', 'binariser:=identity', *MANAGED], name='trainer')
    decision = procs.start(['decision', '--ros-args', '-p', f'policy_path:={tmp_path / "p.json"}',
                            *MANAGED], name='decision')
    for proc in (sim, trainer, decision):
        proc.wait_for('unconfigured: waiting', 60)
    return [sim, trainer, decision]


def _manage(client, command):
    from itrs_msgs.srv import ManageNodes
    return client.request(ManageNodes, '/lifecycle_manager/manage_nodes',
                          ManageNodes.Request(command=command), timeout=60)


def _is_active(client):
    from std_srvs.srv import Trigger
    answer = client.request(Trigger, '/lifecycle_manager/is_active', Trigger.Request())
    return answer.success, json.loads(answer.message)


class _Events(list):
    """(node, goal state) events in the order sent, by their source timestamps."""

    def __init__(self):
        super().__init__()
        self.stamps = []

    def add(self, stamp: int, event: tuple) -> None:
        at = bisect.bisect_right(self.stamps, stamp)
        self.stamps.insert(at, stamp)
        self.insert(at, event)

    def clear(self) -> None:
        super().clear()
        self.stamps.clear()


def _events(client):
    """
    Every node's transition events from now on, as (node, goal state), in the order sent.

    rcl_lifecycle leaves the events' timestamp 0, so the order is the DDS source
    timestamps' (one clock: every node runs on this machine). The order received is not
    it: an executor that finds events of several nodes ready takes them in its own order.
    The manager sends a transition only once the one before it has been answered, so the
    order sent is the order done.
    """
    from lifecycle_msgs.msg import TransitionEvent
    from itrs_ros.nodes.ros_common import volatile_qos
    seen = _Events()
    subscriptions = [
        client.node.create_subscription(
            TransitionEvent, f'{node}/transition_event',
            lambda m, info, node=node: seen.add(info['source_timestamp'],
                                                (node, m.goal_state.label)),
            volatile_qos())
        for node in NODES]
    # volatile: an event sent before its reader matched is lost. Discovery on a loaded
    # machine takes seconds, so wait for the match, then a little for the writer's side.
    assert client.spin_until(
        lambda: all(s.get_publisher_count() for s in subscriptions), 30), 'events unmatched'
    client.spin_until(lambda: False, 0.5)
    return seen


def _primary(events):
    return [(node, goal) for node, goal in events
            if goal in ('unconfigured', 'inactive', 'active', 'finalized')]


def test_startup_brings_the_graph_up_in_order_and_each_command_moves_it_all(
        procs, ros_client, tmp_path):
    from itrs_msgs.srv import ManageNodes

    nodes = _graph(procs, tmp_path)
    events = _events(ros_client)
    manager = procs.start(['lifecycle_manager'], name='manager')
    manager.wait_for('ready: startup', 60)
    # the nodes' own events: every configure before any activate, each pass in bring-up
    # order
    assert ros_client.spin_until(lambda: len(_primary(events)) == 6, 10), events
    assert _primary(events) == [(n, 'inactive') for n in NODES] + [(n, 'active') for n in NODES]
    assert _is_active(ros_client) == (True, dict.fromkeys(NODES, 'active'))
    assert train_step(ros_client, 3).success

    events.clear()
    paused = _manage(ros_client, ManageNodes.Request.PAUSE)
    assert paused.success, paused.message
    assert ros_client.spin_until(lambda: len(_primary(events)) == 3, 10), events
    assert _primary(events) == [(n, 'inactive') for n in reversed(NODES)]
    active, states = _is_active(ros_client)
    assert not active and set(states.values()) == {'inactive'}
    refused = train_step(ros_client, 1)
    assert not refused.success and 'inactive' in refused.message

    assert _manage(ros_client, ManageNodes.Request.RESUME).success
    assert train_step(ros_client, 2).success
    reset = _manage(ros_client, ManageNodes.Request.RESET)
    assert reset.success, reset.message
    assert [_state(ros_client, n) for n in NODES] == ['unconfigured'] * 3
    # a configure-time parameter can be set again, and the next startup reads it
    assert _set(ros_client, 'seed', 7).successful
    again = _manage(ros_client, ManageNodes.Request.STARTUP)
    assert again.success and 'configure /simulator' in again.message, again.message
    assert _is_active(ros_client)[0]

    unknown = _manage(ros_client, 9)
    assert not unknown.success and 'unknown command 9' in unknown.message
    down = _manage(ros_client, ManageNodes.Request.SHUTDOWN)
    assert down.success, down.message
    assert [_state(ros_client, n) for n in NODES] == ['finalized'] * 3
    refused = _manage(ros_client, ManageNodes.Request.STARTUP)
    assert not refused.success
    assert '/simulator is finalized: its process must be restarted' in refused.message
    for proc in [manager, *nodes]:
        assert proc.stop(signal.SIGINT) == 0, proc.output()
        assert 'Traceback' not in proc.output(), proc.output()


def test_a_configure_that_fails_stops_startup_before_any_node_is_active(
        procs, ros_client, tmp_path):
    from itrs_msgs.srv import ManageNodes

    sim, trainer, decision = _graph(procs, tmp_path, simulator=('-p', 'backend:=nope'))
    manager = procs.start(['lifecycle_manager'], name='manager')
    manager.wait_for('startup failed: configure /simulator refused or failed', 60)
    sim.wait_for('configure failed: backend must be one of', 10)
    assert [_state(ros_client, n) for n in NODES] == ['unconfigured'] * 3
    assert 'nodes now' in manager.output()

    assert _set(ros_client, 'backend', 'synthetic').successful
    answer = _manage(ros_client, ManageNodes.Request.STARTUP)
    assert answer.success, answer.message
    assert _is_active(ros_client)[0]
    assert all(p.proc.poll() is None for p in (sim, trainer, decision, manager))


def test_the_manager_reports_a_transition_it_did_not_send_and_a_node_that_goes(
        procs, ros_client, tmp_path):
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from itrs_msgs.srv import ManageNodes

    sim, trainer, decision = _graph(procs, tmp_path)
    # bring_back off: here the next startup brings the restarted node up. The short
    # find_timeout is for the node that goes, so the first startup waits for discovery.
    manager = procs.start(['lifecycle_manager', '--ros-args', '-p', 'find_timeout:=2.0',
                           '-p', 'bring_back:=false', '-p', 'autostart:=false'],
                          name='manager')
    for node in NODES:
        manager.wait_for(f'{node} is up', 60)
    answer = _manage(ros_client, ManageNodes.Request.STARTUP)
    assert answer.success, answer.message
    health = []
    ros_client.node.create_subscription(DiagnosticArray, '/diagnostics', health.append, 10)

    def status(node):
        """Return the manager's newest status of ``node`` (the trainer publishes there too)."""
        for msg in reversed(health):
            for s in msg.status:
                if s.name == f'lifecycle_manager: {node}':
                    return s.level, s.message
        return None

    assert _change(ros_client, '/trainer', label='deactivate')
    manager.wait_for('/trainer went active -> inactive through deactivating, not sent', 10)
    assert _is_active(ros_client) == (False, {'/simulator': 'active', '/trainer': 'inactive',
                                              '/decision': 'active'})
    assert ros_client.spin_until(
        lambda: status('/trainer') == (DiagnosticStatus.WARN, 'inactive'), 5), status('/trainer')

    # a process that exits withdraws its services at once (one killed is dropped when its
    # DDS participant's lease runs out: Fast DDS's default is 20 s)
    assert decision.stop(signal.SIGINT) == 0
    manager.wait_for('/decision is gone', 10)
    assert _is_active(ros_client)[1]['/decision'] == 'gone'
    assert ros_client.spin_until(
        lambda: status('/decision') == (DiagnosticStatus.ERROR, 'gone: no lifecycle services'),
        5), status('/trainer')
    # startup reads every node's state first: one it cannot find fails the command, by
    # name, before any transition is sent
    answer = _manage(ros_client, ManageNodes.Request.STARTUP)
    assert not answer.success
    assert '/decision: no lifecycle services within 2 s' in answer.message, answer.message
    assert _state(ros_client, '/trainer') == 'inactive'

    # the node restarted: the manager sees it come back, and startup brings all three up
    procs.start(['decision', '--ros-args', '-p', f'policy_path:={tmp_path / "p.json"}',
                 *MANAGED], name='decision_again').wait_for('unconfigured: waiting', 60)
    manager.wait_for('/decision is up', 10, times=2)
    answer = _manage(ros_client, ManageNodes.Request.STARTUP)
    assert answer.success, answer.message
    assert 'configure /decision' in answer.message and 'activate /trainer' in answer.message
    assert _is_active(ros_client) == (True, dict.fromkeys(NODES, 'active'))
    assert manager.proc.poll() is None
    assert manager.stop(signal.SIGINT) == 0 and 'Traceback' not in manager.output()


def test_a_node_that_does_not_answer_fails_a_command_in_bounded_time(procs, ros_client):
    import time

    from itrs_msgs.srv import ManageNodes

    sim = procs.start(['simulator', '--ros-args', '-p', 'backend:=synthetic', *MANAGED],
                      name='simulator')
    sim.wait_for('unconfigured: waiting', 60)
    manager = procs.start(['lifecycle_manager', '--ros-args', '-p', 'node_names:=[simulator]',
                           '-p', 'autostart:=false', '-p', 'find_timeout:=3.0'], name='manager')
    manager.wait_for('/simulator is up', 60)             # its services are known
    sim.send_signal(signal.SIGSTOP)                      # alive, listed, never answering
    try:
        t0 = time.monotonic()
        answer = _manage(ros_client, ManageNodes.Request.STARTUP)
        took = time.monotonic() - t0
        assert not answer.success
        assert '/simulator: get_state unanswered for 3 s' in answer.message, answer.message
        assert took < 20, took
        # the manager answered the command and still answers
        assert not _is_active(ros_client)[0]
    finally:
        sim.send_signal(signal.SIGCONT)
    answer = _manage(ros_client, ManageNodes.Request.STARTUP)
    assert answer.success, answer.message
    assert _is_active(ros_client) == (True, {'/simulator': 'active'})


def test_startup_waits_for_the_recorder_so_the_bag_holds_the_bring_up(
        procs, ros_client, tmp_path):
    from itrs_ros.tools.bag import read_messages
    from ros_harness import wait_recorded

    _graph(procs, tmp_path)
    manager = procs.start(['lifecycle_manager', '--ros-args',
                           '-p', 'wait_for_recorder:=recorder/status'], name='manager')
    manager.wait_for('managing /simulator', 30)
    # no recorder yet: nothing is configured while the manager waits for one
    ros_client.spin_until(lambda: False, 3.0)
    assert [_state(ros_client, n) for n in NODES] == ['unconfigured'] * 3
    topics = [f'{n}/transition_event' for n in NODES]
    recorder = procs.start(['episode_recorder', '--ros-args', '-p', f'bag_path:={tmp_path / "b"}',
                            '-p', f"topics:=[{', '.join(topics)}]"], name='recorder')
    manager.wait_for('the recorder \\(/recorder/status\\) records /simulator/transition_event, '
                     '/trainer/transition_event, /decision/transition_event', 30)
    manager.wait_for('ready: startup', 60)
    wait_recorded(ros_client, dict.fromkeys(topics, 4), 30)
    assert recorder.stop(signal.SIGINT) == 0, recorder.output()
    for topic in topics:
        events = [m.goal_state.label for _, _, m in read_messages(tmp_path / 'b', [topic])]
        assert events == ['configuring', 'inactive', 'activating', 'active'], (topic, events)


def test_startup_goes_on_without_a_recorder_that_does_not_come(procs, ros_client, tmp_path):
    _graph(procs, tmp_path)
    manager = procs.start(['lifecycle_manager', '--ros-args', '-p', 'find_timeout:=3.0',
                           '-p', 'wait_for_recorder:=recorder/status'], name='manager')
    manager.wait_for('startup goes on without waiting for the recorder: no /recorder/status '
                     'service after 3 s', 30)
    manager.wait_for('ready: startup', 60)
    assert _is_active(ros_client) == (True, dict.fromkeys(NODES, 'active'))
    assert manager.stop(signal.SIGINT) == 0 and 'Traceback' not in manager.output()


def test_a_node_that_restarts_is_brought_back_to_where_the_graph_is(procs, ros_client, tmp_path):
    from itrs_msgs.srv import ManageNodes

    sim, trainer, decision = _graph(procs, tmp_path)
    manager = procs.start(['lifecycle_manager'], name='manager')
    manager.wait_for('ready: startup', 60)

    def restart(proc, sig, name):
        assert proc.stop(sig) == (0 if sig == signal.SIGINT else -sig)
        again = procs.start(['simulator', '--ros-args', '-p', 'backend:=synthetic', *MANAGED],
                            name=name)
        again.wait_for('unconfigured: waiting', 60)
        return again

    # killed and started again at once, as a respawn does: its services never went away
    # (the dead participant's lease has not run out), and it says nothing as it starts
    sim = restart(sim, signal.SIGKILL, 'simulator_again')
    manager.wait_for('/simulator restarted: it was active and is unconfigured', 15)
    manager.wait_for('brought /simulator back: configure, activate', 30)
    assert _is_active(ros_client) == (True, dict.fromkeys(NODES, 'active'))
    assert train_step(ros_client, 2).success

    # a paused graph: the node that comes back is configured and stays paused
    assert _manage(ros_client, ManageNodes.Request.PAUSE).success
    sim = restart(sim, signal.SIGINT, 'simulator_third')
    manager.wait_for('brought /simulator back: configure;', 30)
    assert _state(ros_client, '/simulator') == 'inactive'
    assert _manage(ros_client, ManageNodes.Request.RESUME).success

    # a cleanup by hand is no restart: the node stays where it was put
    assert _change(ros_client, '/decision', label='deactivate')
    assert _change(ros_client, '/decision', label='cleanup')
    ros_client.spin_until(lambda: False, 6.0)        # its watch asks six times
    assert _state(ros_client, '/decision') == 'unconfigured'
    assert 'brought /decision back' not in manager.output()
    assert manager.stop(signal.SIGINT) == 0 and 'Traceback' not in manager.output()


def test_a_node_unconfigured_without_an_event_has_restarted_only_if_it_is_a_new_process(
        procs, ros_client):
    from itrs_msgs.srv import ManageNodes
    from std_srvs.srv import Trigger

    stand_in = [sys.executable, str(Path(__file__).with_name('lifecycle_stand_in.py')), 'peer']
    peer = procs.start(stand_in, name='peer')
    peer.wait_for('peer: unconfigured', 30)
    manager = procs.start(['lifecycle_manager', '--ros-args', '-p', 'node_names:=[peer]',
                           '-p', 'events_wait:=3.0'], name='manager')
    manager.wait_for('ready: startup', 60)

    # the same process goes unconfigured and its events never come (they come late under
    # load): the manager takes the state once it has waited for them, and sends nothing
    assert ros_client.request(Trigger, '/peer/drop_silently', Trigger.Request()).success
    manager.wait_for('/peer went active -> unconfigured by a transition whose events did not '
                     'come within 3 s', 30)
    assert _is_active(ros_client) == (False, {'/peer': 'unconfigured'})
    assert 'restarted' not in manager.output() and 'brought' not in manager.output()
    assert peer.output().count('change_state') == 2, peer.output()      # the startup's

    # a new process in its place, as silent: its transition_event publisher is one the
    # manager had not seen, so it is a restart at once, and the node is brought back
    assert _manage(ros_client, ManageNodes.Request.STARTUP).success
    assert peer.stop(signal.SIGKILL) == -signal.SIGKILL
    again = procs.start(stand_in, name='peer_again')
    again.wait_for('peer: unconfigured', 30)
    manager.wait_for('/peer restarted: it was active and is unconfigured', 8)
    manager.wait_for('brought /peer back: configure, activate', 30)
    assert _is_active(ros_client) == (True, {'/peer': 'active'})
    assert manager.stop(signal.SIGINT) == 0 and 'Traceback' not in manager.output()
