"""
The lifecycle manager: brings the managed nodes up and down together, in order.

Started with the managed nodes' ``autostart:=false``, it configures and then activates
them (``autostart``, the default), and serves

- ``lifecycle_manager/manage_nodes`` (itrs_msgs/ManageNodes): startup, pause, resume,
  reset or shutdown the whole list, in bring-up order going up and against it going
  down (``lifecycle_plan``);
- ``lifecycle_manager/is_active`` (std_srvs/Trigger): success when every node is
  active; the message holds each node's state (JSON).

It follows each node's ``transition_event`` and the presence of its lifecycle services:
a transition it did not send (``ros2 lifecycle set`` by hand, a node's own error) and a
node that goes away are logged, and ``/diagnostics`` carries one status per node. A
configured node found unconfigured is taken for a restart (a respawn) only when its
``transition_event`` comes from a publisher the manager had not seen when the node was
configured: a new process is a new DDS participant, while a transition by hand is the
same one, however late its events arrive.

With ``wait_for_recorder`` the autostart waits for an episode recorder to match the
nodes' (volatile) transition events first, so that its bag holds the bring-up too.
"""

from __future__ import annotations

from contextlib import contextmanager
import json
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from itrs_msgs.srv import ManageNodes
from itrs_ros.nodes.goals import tell
from itrs_ros.nodes.lifecycle_plan import CannotPlan, COMMANDS, GOAL, LEADS_TO, plan
from itrs_ros.nodes.node_main import NodeStopping, run_node
from itrs_ros.nodes.ros_common import (advertise, answer_within, declare, Param, subscribe,
                                       volatile_qos)
from lifecycle_msgs.msg import State, Transition, TransitionEvent
from lifecycle_msgs.srv import ChangeState, GetState
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.node import Node
from std_srvs.srv import Trigger

PARAMS = [
    Param('node_names', ['simulator', 'trainer', 'decision'],
          "the managed nodes, in bring-up order (relative names resolve in this node's "
          'namespace)'),
    Param('autostart', True, 'run startup as this node starts'),
    Param('transition_timeout', 60.0, 's a transition may take (a PyBullet trailer of '
          'a thousand boxes settles at configure)', 0.1, 3600.0),
    Param('find_timeout', 30.0, "s to wait for a node's lifecycle services before a "
          'command fails', 0.1, 3600.0),
    Param('bring_back', True, 'bring a node that restarted (it comes back unconfigured, '
          'a respawn) to where the graph is: configured, and activated unless the graph '
          'is paused'),
    Param('events_wait', 10.0, 's to wait for the transition events of a configured node '
          'found unconfigured by its own process (no restart) before the manager takes the '
          'state as it is', 0.5, 600.0),
    Param('wait_for_recorder', '', "an episode recorder's status service (recorder/status): "
          'autostart first waits, up to find_timeout, until that recorder is active and has '
          "matched each managed node's transition_event publisher it records, so that its "
          'bag holds the bring-up; empty: no wait'),
]
# A first request sent as soon as a new node's service shows up can go unanswered while
# the two still discover each other: get_state, which changes nothing, is asked again
# after this long.
ASK_AGAIN = 2.0
# Where the middleware tells no publisher GIDs, a configured node found unconfigured
# with no transition event for this long has restarted (a transition's events may
# arrive after a get_state answer that followed it).
RESTART_SURE = 3.0
# The recorder reports its own side of a match; the publisher's side of it follows
# within the same discovery exchange, given this long.
MATCH_SETTLES = 0.3
CONFIGURED = ('inactive', 'active')


class ManagedPeer:
    """The manager's view of one managed node: its clients and last known state."""

    def __init__(self, node: Node, name: str, group):
        self.name = name
        self.get_state = node.create_client(GetState, f'{name}/get_state', callback_group=group)
        self.change_state = node.create_client(ChangeState, f'{name}/change_state',
                                               callback_group=group)
        self.state = 'unknown'
        self.present = False
        self.sending: str | None = None     # the transition this manager has under way
        self.asking = None                  # (future, when sent) of the watch's get_state
        # since when a configured node is found unconfigured with no transition event (an
        # event may still be on its way), or the state it had when it went away
        self.suspect: float | None = None
        self.lost_from: str | None = None
        self.restarted = False
        # the GIDs of its transition_event publishers seen by the time it was last learned
        # configured: one not among them is a new process
        self.configured_gids: frozenset = frozenset()
        # when the state was last learned from an event or a command's answer: a watch's
        # answer sent before then may be older news
        self.learned_at = 0.0


class LifecycleManager(Node):

    def __init__(self):
        super().__init__('lifecycle_manager')
        self.params = declare(self, PARAMS)
        names = [str(n) for n in self.params['node_names']]
        if not names or len(set(names)) != len(names) or not all(names):
            raise ValueError(f'node_names must list distinct node names, got {names}')
        self._group = group = ReentrantCallbackGroup()
        self.peers = [ManagedPeer(self, self.resolve_service_name(n), group) for n in names]
        self._busy = threading.Lock()
        self._running: str | None = None
        self._goal: str | None = None       # where the last command that succeeded left all
        for peer in self.peers:
            subscribe(self, TransitionEvent, f'{peer.name}/transition_event',
                      lambda msg, peer=peer: self.on_transition_event(peer, msg),
                      volatile_qos(), callback_group=group)
        self.diagnostics_pub = advertise(self, DiagnosticArray, '/diagnostics', volatile_qos())
        self.create_service(ManageNodes, '~/manage_nodes', self.on_manage_nodes,
                            callback_group=group)
        self.create_service(Trigger, '~/is_active', self.on_is_active, callback_group=group)
        self.create_timer(1.0, self.watch, callback_group=group)
        self._autostart_lock = threading.Lock()
        self._autostart_timer = (self.create_timer(0.1, self.autostart, callback_group=group)
                                 if self.params['autostart'] else None)
        self.get_logger().info(f"managing {', '.join(p.name for p in self.peers)}")

    # -- commands -----------------------------------------------------------------------
    def autostart(self) -> None:
        with self._autostart_lock:               # a timer of another thread may fire again
            if self._autostart_timer is None:
                return
            self._autostart_timer.cancel()
            self._autostart_timer = None
        if self.params['wait_for_recorder']:
            self._await_recorder(self.params['wait_for_recorder'])
        ok, message = self.run('startup')
        if ok:
            self.get_logger().info(f'ready: {message}')
        elif self.context.ok():
            self.get_logger().error(message)

    def _await_recorder(self, service: str) -> None:
        """
        Wait until the recorder behind ``service`` records every managed node's transitions.

        The events are volatile: one published before the recorder matched its publisher
        is not in the bag. A recorder that is not ready within find_timeout is logged,
        and the bring-up goes on without it.
        """
        client = self.create_client(Trigger, self.resolve_service_name(service),
                                    callback_group=self._group)
        topics = [f'{p.name}/transition_event' for p in self.peers]
        find = float(self.params['find_timeout'])
        deadline = time.monotonic() + find
        why = f'no {client.srv_name} service'
        try:
            while self.context.ok() and time.monotonic() < deadline:
                left = deadline - time.monotonic()
                if not client.wait_for_service(timeout_sec=min(1.0, max(0.0, left))):
                    continue
                try:
                    status = json.loads(answer_within(client, Trigger.Request(),
                                                      min(ASK_AGAIN, max(0.1, left))).message)
                except (TimeoutError, ValueError) as exc:
                    why = f'{client.srv_name} gave no status ({exc})'
                    continue
                matched = status.get('matched') or {}
                waiting = [t for t in topics if t in matched and matched[t] < 1]
                if status.get('state') == 'active' and not waiting:
                    time.sleep(MATCH_SETTLES)
                    recorded = [t for t in topics if t in matched]
                    self.get_logger().info(f'the recorder ({client.srv_name}) records '
                                           f"{', '.join(recorded) or 'no transition events'}")
                    return
                why = (f"the recorder is {status.get('state')}" if status.get('state') != 'active'
                       else f"the recorder has not matched {', '.join(waiting)}")
                time.sleep(0.1)
            if self.context.ok():
                self.get_logger().warning(f'startup goes on without waiting for the recorder: '
                                          f'{why} after {find:g} s; its bag may miss the '
                                          'bring-up')
        except NodeStopping:
            pass
        finally:
            self.destroy_client(client)

    def on_manage_nodes(self, request, response):
        if request.command >= len(COMMANDS):
            response.success = False
            response.message = (f'unknown command {request.command}: one of '
                                + ', '.join(f'{i} ({c})' for i, c in enumerate(COMMANDS)))
        else:
            # said on arrival: a command may wait long for its nodes (find_timeout)
            self.get_logger().info(f'{COMMANDS[request.command]} requested')
            response.success, response.message = self.run(COMMANDS[request.command])
        # one call site per severity: rclpy refuses a second severity at the same site
        if response.success:
            self.get_logger().info(response.message)
        else:
            self.get_logger().error(response.message)
        return response

    @contextmanager
    def _alone(self, what: str):
        """Yield whether ``what`` may run: one command or bring-back at a time."""
        if not self._busy.acquire(blocking=False):
            yield False
            return
        self._running = what
        try:
            yield True
        finally:
            self._running = None
            self._busy.release()

    def run(self, command: str) -> tuple[bool, str]:
        """Run ``command`` over every node; return (success, what was done or why not)."""
        done: list[str] = []
        with self._alone(command) as alone:
            if not alone:
                return False, f'{command} refused: {self._running} is running'
            try:
                states = {p.name: self._read_state(p) for p in self.peers}
                steps = plan(command, states, [p.name for p in self.peers])
                by_name = {p.name: p for p in self.peers}
                for name, transition in steps:
                    self._send(by_name[name], transition)
                    done.append(f'{transition} {name}')
            except (CannotPlan, TransitionFailed, TimeoutError) as exc:
                if not self.context.ok():
                    return False, f'{command} stopped: the manager is shutting down'
                return False, (f'{command} failed: {exc}'
                               + (f"; done before: {', '.join(done)}" if done else '')
                               + f'; nodes now: {self._states_text()}')
            except NodeStopping:
                return False, f'{command} stopped: the manager is shutting down'
        self._goal = GOAL[command][0]
        what = ', '.join(done) if done else 'nothing to do'
        return True, f'{command}: {what}; nodes now: {self._states_text()}'

    def _read_state(self, peer: ManagedPeer) -> str:
        find = float(self.params['find_timeout'])
        deadline = time.monotonic() + find
        while True:
            left = deadline - time.monotonic()
            if not peer.get_state.wait_for_service(timeout_sec=max(0.0, left)):
                raise TimeoutError(f'{peer.name}: no lifecycle services within {find:g} s '
                                   '(is it running, with that name, as a managed node?)')
            try:
                answer = answer_within(peer.get_state, GetState.Request(),
                                       min(ASK_AGAIN, max(0.1, left)))
            except TimeoutError:
                if time.monotonic() > deadline:
                    raise TimeoutError(f'{peer.name}: get_state unanswered for {find:g} s')
                continue
            self._learned(peer, answer.current_state.label)
            peer.present = True
            return peer.state

    def _send(self, peer: ManagedPeer, transition: str) -> None:
        timeout = float(self.params['transition_timeout'])
        peer.sending = transition
        try:
            answer = answer_within(peer.change_state,
                                   ChangeState.Request(transition=Transition(label=transition)),
                                   timeout)
        except TimeoutError:
            raise TransitionFailed(f'{transition} {peer.name}: no answer within {timeout:g} s')
        finally:
            peer.sending = None
        if not answer.success:
            # the node says why in its own log; its state tells where it stayed
            self._read_state(peer)
            raise TransitionFailed(f'{transition} {peer.name} refused or failed (its log says '
                                   f'why); it is {peer.state}')
        self._learned(peer, LEADS_TO[transition])

    def _learned(self, peer: ManagedPeer, state: str) -> None:
        """Take ``state`` as the node's, as of now."""
        peer.state, peer.learned_at = state, time.monotonic()
        if state in CONFIGURED:
            peer.configured_gids = peer.configured_gids | self._event_gids(peer)

    def _event_gids(self, peer: ManagedPeer) -> frozenset:
        """Return the GIDs of the node's transition_event publishers the graph knows now."""
        return frozenset(bytes(info.endpoint_gid) for info in
                         self.get_publishers_info_by_topic(f'{peer.name}/transition_event'))

    def _states_text(self) -> str:
        return json.dumps({p.name: p.state for p in self.peers})

    def on_is_active(self, request, response):
        response.success = all(p.present and p.state == 'active' for p in self.peers)
        response.message = json.dumps(
            {p.name: p.state if p.present else 'gone' for p in self.peers})
        return response

    # -- watching -----------------------------------------------------------------------
    def on_transition_event(self, peer: ManagedPeer, msg: TransitionEvent) -> None:
        label = msg.goal_state.label
        peer.learned_at, peer.suspect = time.monotonic(), None      # no restart: a transition
        if msg.goal_state.id > State.PRIMARY_STATE_FINALIZED:
            return                      # configuring, activating...: the goal comes next
        ours = peer.sending is not None and LEADS_TO.get(peer.sending) == label
        if not ours and label != peer.state:
            how = ('after an error' if msg.start_state.id == State.TRANSITION_STATE_ERRORPROCESSING
                   else f'through {msg.start_state.label}, not sent by the manager')
            self.get_logger().warning(f'{peer.name} went {peer.state} -> {label} {how}')
        self._learned(peer, label)

    def watch(self) -> None:
        """
        Note nodes that come, go and restart; publish each node's state on /diagnostics.

        Every node's state is asked each time: a node killed and started again (a respawn)
        is back before its old DDS participant's lease runs out, so its services never
        disappear, and it starts unconfigured without a transition event.
        """
        for peer in self.peers:
            present = peer.get_state.service_is_ready()
            if present != peer.present:
                if present:
                    self.get_logger().info(f'{peer.name} is up')
                else:
                    self.get_logger().error(f'{peer.name} is gone: its lifecycle services '
                                            'disappeared')
                    peer.lost_from = peer.lost_from or peer.state
                    peer.state = 'unknown'
                peer.present = present
            if peer.asking is not None and time.monotonic() - peer.asking[1] > ASK_AGAIN:
                # sent to a process that died: no answer will come
                peer.get_state.remove_pending_request(peer.asking[0])
                peer.asking = None
            if peer.present and peer.asking is None:
                self._ask_state(peer)
            if peer.restarted:
                self._bring_back(peer)
        tell(self, lambda: self.diagnostics_pub.publish(self.diagnostics()))

    def _ask_state(self, peer: ManagedPeer) -> None:
        def on_answer(future) -> None:
            peer.asking = None
            if future.exception() is not None or future.result() is None:
                return
            label = future.result().current_state.label
            if self._running is not None or peer.sending is not None:
                return                          # a command moves it; its answers tell
            if peer.learned_at >= sent:
                return                          # an event or a command told more since
            configured = (peer.lost_from or peer.state) in CONFIGURED
            if label == 'unconfigured' and configured:
                if peer.suspect is None:
                    peer.suspect = sent
                waited = sent - peer.suspect
                known = peer.configured_gids
                new_process = bool(known) and not self._event_gids(peer) <= known
                if peer.lost_from or new_process or (not known and waited >= RESTART_SURE):
                    self.get_logger().warning(
                        f'{peer.name} restarted: it was {peer.lost_from or peer.state} and is '
                        'unconfigured, with no transition to it')
                    peer.restarted = bool(self.params['bring_back'])
                elif known and waited >= float(self.params['events_wait']):
                    # a transition by hand whose events were lost: its events, and a new
                    # process's publisher, normally come well within events_wait
                    self.get_logger().warning(
                        f'{peer.name} went {peer.state} -> unconfigured by a transition whose '
                        f"events did not come within {self.params['events_wait']:g} s (the "
                        'same process: no restart)')
                else:
                    return                      # its events, or a new publisher, may follow
            # the state only: a publisher found now may already be a new process's
            peer.lost_from, peer.suspect = None, None
            peer.state = label
        sent = time.monotonic()
        future = peer.get_state.call_async(GetState.Request())
        peer.asking = (future, sent)
        future.add_done_callback(on_answer)

    def _bring_back(self, peer: ManagedPeer) -> None:
        """Take a restarted node to where the last command left the graph, once."""
        if self._goal not in CONFIGURED:
            peer.restarted = False              # the graph is down: it stays down with it
            return
        with self._alone('bring back') as alone:
            if not alone:
                return                          # a command runs: the next watch tries
            peer.restarted = False
            steps = ['configure'] + (['activate'] if self._goal == 'active' else [])
            try:
                for transition in steps:
                    self._send(peer, transition)
                self.get_logger().info(f"brought {peer.name} back: {', '.join(steps)}; nodes "
                                       f'now: {self._states_text()}')
            except (TransitionFailed, TimeoutError) as exc:
                self.get_logger().error(f'could not bring {peer.name} back: {exc}; nodes now: '
                                        f'{self._states_text()}')
            except NodeStopping:
                pass

    def diagnostics(self) -> DiagnosticArray:
        msg = DiagnosticArray()
        msg.header.stamp = self.get_clock().now().to_msg()
        for peer in self.peers:
            if not peer.present:
                level, text = DiagnosticStatus.ERROR, 'gone: no lifecycle services'
            elif peer.state == 'active':
                level, text = DiagnosticStatus.OK, 'active'
            elif peer.state in ('finalized', 'unknown'):
                level, text = DiagnosticStatus.ERROR, peer.state
            else:
                level, text = DiagnosticStatus.WARN, peer.state
            msg.status.append(DiagnosticStatus(level=level, name=f'lifecycle_manager: {peer.name}',
                                               message=text, hardware_id=peer.name))
        return msg


class TransitionFailed(RuntimeError):
    """A node refused a transition, failed it, or did not answer in time."""


def main(argv=None) -> int:
    from itrs_ros.nodes.dispatch_executor import DispatchExecutor
    return run_node(LifecycleManager, prog='lifecycle_manager', argv=argv,
                    description='Brings the managed nodes up and down together, in order.',
                    parameters=[p.help_row() for p in PARAMS],
                    executor_factory=lambda: DispatchExecutor(num_threads=3))
