"""
The Simulator protocol over ROS 2.

Simulator nodes are seen through their ``Simulate`` / ``Reset`` services and the
features topic.

The ITRS loop (``itrs_ros.core.itrs``) runs unchanged over this adapter inside the trainer
node, and the decision node drives unload episodes with it.

A pool: the first simulator (the *primary*) holds the episode: commits (transitions)
and resets go to it, and the features topic describes its current state. The trials of
one state (``simulate_many``, the NUSE-selected actions) go to whichever simulators are
free, concurrently; every request carries the state's serialised spec
(``Simulate.state_spec``: trailer seed + committed action history), so any simulator
can serve any state, and a primary that restarted (a respawn) rebuilds the state and
goes on with the episode where it was. When the transition commits an action that another
simulator tried, the primary adopts that outcome (``Simulate.adopt_spec``) instead of
running it again, so each physics run happens once in the pool. A call that times out,
fails in the simulator, or finds it inactive (lifecycle) quarantines that simulator for
a while and is retried on another;
its late answer, if any, is dropped, so every trial is answered, and recorded by the
caller, exactly once.

Calls block the calling thread (never the executor's): the node must be spun by
another thread, e.g. a MultiThreadedExecutor.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
import json
import threading
import time
from typing import Callable, Iterator, Sequence

from itrs_msgs.msg import Features
from itrs_msgs.srv import Reset, Simulate
from itrs_ros.core.simulator import Outcome
from itrs_ros.nodes.node_main import NodeStopping
from itrs_ros.nodes.ros_common import (answer_within, GaveUp, latched_qos,
                                       simulator_cannot_serve, SIMULATOR_INACTIVE, subscribe,
                                       volatile_qos, when_restarted)
from lifecycle_msgs.msg import State, TransitionEvent
import numpy as np
from rclpy.callback_groups import ReentrantCallbackGroup
from rclpy.node import Node
from std_srvs.srv import Trigger

SIMULATE_TYPE = 'itrs_msgs/srv/Simulate'
# While a restarted or inactive primary is awaited, it is asked this often whether it is
# active again: its activation event alone can go unheard (see wait_active).
ACTIVE_PROBE = 1.0


class SimulatorUnavailable(RuntimeError):
    """No simulator answered (or all failed) within the timeouts and retries."""


def _service(namespace: str, name: str) -> str:
    namespace = namespace.rstrip('/')
    return f'{namespace}/sim/{name}' if namespace else f'sim/{name}'


def simulate_service(node: Node, namespace: str = '') -> str:
    """Return the resolved name of the Simulate service of the simulator in ``namespace``."""
    return node.resolve_service_name(_service(namespace, 'simulate'))


@dataclass
class Endpoint:
    """One simulator node of the pool."""

    namespace: str
    simulate: object
    reset: object
    describe: object
    served: int = 0
    failures: int = 0
    quarantined_until: float = 0.0
    busy: bool = False
    seconds: float = 0.0
    last_error: str = ''
    # set when the simulator's lifecycle goes to active (its transition events)
    activated: threading.Event = field(default_factory=threading.Event)
    # the node found serving this simulator's services (find_simulator_nodes)
    node_name: str = ''

    def available(self, now: float) -> bool:
        return not self.busy and now >= self.quarantined_until and self.simulate.service_is_ready()


@dataclass
class _Call:
    action: int
    endpoint: Endpoint
    future: object
    started: float
    attempt: int
    restarted: Callable[[], str | None]     # when_restarted, made as the request went out


@dataclass
class PoolStats:
    per_simulator: dict = field(default_factory=dict)


class RosSimulator:
    def __init__(self, node: Node, action_names: Sequence[str], *,
                 simulators: Sequence[str] = ('',),
                 features_topic: str = 'perception/features', timeout: float = 120.0,
                 retries: int = 2, features_timeout: float = 60.0, quarantine: float = 30.0,
                 give_up: Callable[[], str | None] | None = None):
        self.node = node
        # asked while a call waits: a reason ends it (the caller knows the simulator died)
        self.give_up = give_up
        # None: the action set is the primary simulator's (asked for on first use).
        # The configured action set (None: the primary's), checked against what the
        # primary serves on first use.
        self._names = tuple(action_names) if action_names else None
        self._names_checked = False
        self.timeout = float(timeout)
        self.retries = int(retries)
        self.features_timeout = float(features_timeout)
        self.quarantine = float(quarantine)
        self._group = ReentrantCallbackGroup()
        self.endpoints: list[Endpoint] = []
        for ns in (simulators or ('',)):
            self._add_endpoint(ns)
        self._features: dict[int, Features] = {}
        self._specs: dict[int, str] = {}
        # (state, action) -> outcome spec
        self._outcomes_elsewhere: dict[tuple[int, int], str] = {}
        self._latest: Features | None = None
        self._cond = threading.Condition()
        self._aborted = False
        subscribe(node, Features, features_topic, self._on_features, latched_qos(),
                  callback_group=self._group)
        self._state_id: int | None = None
        self._done = False
        self.calls = 0
        self.failures = 0

    # -- the Simulator protocol --------------------------------------------------------
    @property
    def action_names(self) -> Sequence[str]:
        """
        Return the action set, the primary simulator's (``sim/describe``).

        A configured set that differs from it is refused (ValueError) before anything
        is simulated, so no outcome is ever stored under another action's name.
        """
        if not self._names_checked:
            served = self.describe_primary()['action_names']
            if self._names is not None and self._names != served:
                raise ValueError(f'action set mismatch: configured {list(self._names)}, the '
                                 f'simulator serves {list(served)}')
            self._names, self._names_checked = served, True
        return self._names

    def describe_primary(self) -> dict:
        """Ask what the primary simulator serves (``sim/describe``): its action set, backend."""
        answer = self._call_primary(self.primary.describe, Trigger.Request(), 'Describe')
        try:
            info = json.loads(answer.message)
            names = tuple(str(n) for n in info['action_names'])
        except (ValueError, KeyError, TypeError) as exc:
            raise ValueError(f'simulator describe answer unreadable: {exc}') from None
        if not names:
            raise ValueError('the simulator serves no actions')
        info['action_names'] = names
        return info

    @property
    def primary(self) -> Endpoint:
        return self.endpoints[0]

    @property
    def state_id(self) -> int:
        if self._state_id is None:
            self._state_id = int(self._wait_features(None).state_id)
        return self._state_id

    @property
    def done(self) -> bool:
        return self._done

    def reset(self, seed: int) -> int:
        answer = self._call_primary(self.primary.reset, Reset.Request(seed=int(seed)), 'Reset')
        if not answer.success:
            raise ValueError(f'reset rejected: {answer.message}')
        self._state_id = int(answer.state_id)
        self._remember_spec(self._state_id, answer.state_spec)
        self._done = False
        return self._state_id

    def observe(self) -> np.ndarray:
        return self._vector(self._wait_features(self.state_id))

    def restore(self, state_id: int) -> None:
        """
        Continue from ``state_id`` (a resumed training loop).

        The primary serves any state it still knows, and its features topic keeps the
        recent ones.
        """
        self._state_id = int(state_id)
        self._done = False

    # -- StateSpecs: what a resumed trainer stored of its current state -----------------
    def state_spec(self, state_id: int | None = None) -> str:
        """Return the spec a simulator gave of ``state_id`` ('' when none was given)."""
        return self._specs.get(self.state_id if state_id is None else int(state_id), '')

    def load_state_spec(self, spec: str, make_current: bool = False) -> int:
        """
        Take a stored spec of a state; return the state's id.

        The spec goes with every request on that state, so any simulator of the pool (a
        restarted one too) can rebuild it. ``make_current`` resets the primary to it
        (``Reset.state_spec``): its features topic then describes that state.
        """
        if make_current:
            answer = self._call_primary(self.primary.reset, Reset.Request(state_spec=spec),
                                        'Reset')
            if not answer.success:
                raise ValueError(f'reset to a stored state rejected: {answer.message}')
            # a state that ends its episode: the loop starts the next trailer
            self._state_id, self._done = int(answer.state_id), bool(answer.trailer_empty)
            self._remember_spec(self._state_id, answer.state_spec or spec)
            return self._state_id
        try:
            state_id = int(json.loads(spec)['state_id'])
        except (TypeError, ValueError, KeyError) as exc:
            raise ValueError(f'state spec without a state_id: {exc}') from None
        self._remember_spec(state_id, spec)
        return state_id

    def simulate(self, state_id: int, action: int, commit: bool = False) -> Outcome:
        if not commit:
            return next(iter(self.simulate_many(state_id, [action])))
        # A trial of this action run on another simulator: the primary adopts its outcome.
        adopt = self._outcomes_elsewhere.pop((int(state_id), int(action)), '')
        request = Simulate.Request(state_id=int(state_id), action=int(action), commit=True,
                                   adopt_spec=adopt, state_spec=self._specs.get(int(state_id), ''))
        answer = self._call_primary(self.primary.simulate, request, 'Simulate')
        if not answer.success:
            raise ValueError(answer.message)
        self.primary.served += 1
        outcome = self._outcome(state_id, action, answer, commit=True)
        self._state_id = outcome.next_state_id
        self._remember_spec(outcome.next_state_id, answer.next_state_spec)
        self._done = outcome.trailer_empty
        return outcome

    def simulate_many(self, state_id: int, actions: Sequence[int]) -> Iterator[Outcome]:
        """
        Run trials (commit=false) of ``actions`` on ``state_id``.

        They run concurrently on the free simulators; outcomes are yielded as they
        complete, each exactly once.
        """
        in_flight: list[_Call] = []
        try:
            yield from self._trials(state_id, actions, in_flight)
        finally:
            # however the run ends (given up, a failure, the caller closing the generator),
            # no simulator stays busy with a request nobody waits for
            for call in in_flight:
                call.endpoint.simulate.remove_pending_request(call.future)
                call.endpoint.busy = False

    def _trials(self, state_id: int, actions: Sequence[int],
                in_flight: list[_Call]) -> Iterator[Outcome]:
        """Dispatch and collect the trials of simulate_many; ``in_flight`` holds those sent."""
        spec = self._specs.get(int(state_id), '')
        todo = deque((int(a), 0) for a in actions)
        wake = threading.Event()
        last_error = ''
        started = time.monotonic()
        limit = (1 + self.retries) * max(1, len(self.endpoints))
        while todo or in_flight:
            reason = self._given_up()
            if reason:
                raise SimulatorUnavailable(f'Simulate on state {state_id} given up: {reason}')
            now = time.monotonic()
            for ep in self.endpoints:
                if not todo:
                    break
                # a simulator other than the primary needs the state's spec to rebuild it
                if ep.available(now) and (ep is self.primary or spec):
                    action, attempt = todo.popleft()
                    # the primary gets it too: one that restarted (a respawn) knows no state
                    request = Simulate.Request(state_id=int(state_id), action=action, commit=False,
                                               state_spec=spec)
                    ep.busy = True
                    self.calls += 1
                    restarted = when_restarted(self.node, ep.simulate)
                    future = ep.simulate.call_async(request)
                    future.add_done_callback(lambda _f: wake.set())
                    in_flight.append(_Call(action, ep, future, now, attempt, restarted))
            if not in_flight:
                if now > max(started, self._latest_quarantine_end()) + self.timeout:
                    raise SimulatorUnavailable(
                        f'no simulator available for state {state_id} within '
                        f'{self.timeout} s: {last_error or "none is serving"}')
                time.sleep(0.05)
                continue
            wake.wait(0.05)
            wake.clear()
            now = time.monotonic()
            for call in list(in_flight):
                ep = call.endpoint
                if call.future.done():
                    in_flight.remove(call)
                    ep.busy = False
                    answer = call.future.result()
                    if answer is not None and answer.success:
                        ep.served += 1
                        ep.seconds += float(answer.wall_seconds)
                        if ep is not self.primary and answer.next_state_spec:
                            key = (int(state_id), call.action)
                            self._outcomes_elsewhere[key] = answer.next_state_spec
                            while len(self._outcomes_elsewhere) > 64:
                                self._outcomes_elsewhere.pop(next(iter(self._outcomes_elsewhere)))
                        yield self._outcome(state_id, call.action, answer, commit=False)
                        continue
                    message = answer.message if answer is not None else 'empty answer'
                    if answer is not None and not simulator_cannot_serve(message):
                        raise ValueError(message)          # the request itself is wrong
                    ep.last_error = message
                    last_error = f'{ep.namespace or "/"}: {message}'
                elif call.restarted():
                    # the request went to a process that died and was started again (a
                    # respawn): the new one gets it again
                    in_flight.remove(call)
                    ep.simulate.remove_pending_request(call.future)
                    ep.busy = False
                    self.node.get_logger().warning(
                        f'Simulate on {ep.namespace or "/"}: its simulator restarted before '
                        f'it answered; sending action {call.action} again')
                    todo.appendleft((call.action, call.attempt))
                    continue
                elif now - call.started > self.timeout:
                    in_flight.remove(call)
                    ep.simulate.remove_pending_request(call.future)   # a late answer is dropped
                    ep.busy = False
                    ep.last_error = f'no answer within {self.timeout} s'
                    last_error = f'{ep.namespace or "/"}: {ep.last_error}'
                else:
                    continue
                # failed or timed out: quarantine the simulator, retry the action elsewhere
                ep.failures += 1
                self.failures += 1
                ep.quarantined_until = now + self.quarantine
                ep.activated.clear()
                self.node.get_logger().warning(
                    f'Simulate on {ep.namespace or "/"} failed ({last_error}); '
                    f'retrying action {call.action} elsewhere')
                if call.attempt + 1 >= limit:
                    raise SimulatorUnavailable(
                        f'Simulate of action {call.action} on state {state_id} failed '
                        f'{call.attempt + 1} times: {last_error}')
                todo.append((call.action, call.attempt + 1))

    # -- pool management ----------------------------------------------------------------
    def discover_simulators(self) -> list[str]:
        """
        Add every node serving the Simulate contract (``<ns>/sim/simulate``).

        Its owner calls it (the trainer, once a second), never a dispatch.
        """
        known = {self._resolved(ep.namespace) for ep in self.endpoints}
        for name, types in self.node.get_service_names_and_types():
            if SIMULATE_TYPE in types and name.endswith('/sim/simulate'):
                ns = name[:-len('/sim/simulate')]
                if self._resolved(ns) not in known:
                    self._add_endpoint(ns)
                    known.add(self._resolved(ns))
        return [ep.namespace for ep in self.endpoints]

    def find_simulator_nodes(self) -> None:
        """
        Name the node behind each simulator; follow its transition events if renamed.

        An activation ends a quarantine only if its event is heard, and a simulator node
        need not be called ``simulator`` (``-r __node:=...``). Asked once a second by
        the owner until each simulator's node is found; never by a dispatch.
        """
        for ep in self.endpoints:
            if ep.node_name or not ep.simulate.service_is_ready():
                continue
            served = self._resolved(ep.namespace)          # /<ns>/sim/simulate
            home = served[:-len('/sim/simulate')] or '/'
            for name, ns in self.node.get_node_names_and_namespaces():
                if ns != home:
                    continue
                try:
                    services = self.node.get_service_names_and_types_by_node(name, ns)
                except Exception:   # the node went away between the two graph queries
                    continue
                if any(service == served for service, _ in services):
                    ep.node_name = f'{ns.rstrip("/")}/{name}'
                    if name != 'simulator':       # the default was followed from the start
                        self._follow_transitions(ep, ep.node_name)
                        self.node.get_logger().info(
                            f'simulator {ep.namespace or "/"} is node {ep.node_name}: '
                            'following its transition events')
                    break

    def stats(self) -> dict:
        return {(ep.namespace or '/'): {'served': ep.served, 'failures': ep.failures,
                                        'sim_seconds': round(ep.seconds, 3)}
                for ep in self.endpoints}

    def _resolved(self, namespace: str) -> str:
        return simulate_service(self.node, namespace)

    def _add_endpoint(self, namespace: str) -> None:
        namespace = namespace.rstrip('/')
        endpoint = Endpoint(
            namespace=namespace,
            simulate=self.node.create_client(Simulate, _service(namespace, 'simulate'),
                                             callback_group=self._group),
            reset=self.node.create_client(Reset, _service(namespace, 'reset'),
                                          callback_group=self._group),
            describe=self.node.create_client(Trigger, _service(namespace, 'describe'),
                                             callback_group=self._group))
        self.endpoints.append(endpoint)
        self._follow_transitions(endpoint, f'{namespace}/simulator')

    def _follow_transitions(self, endpoint: Endpoint, node_name: str) -> None:
        # An activation ends the simulator's quarantine: one set aside while inactive
        # (restarted, or deactivated by hand) serves again as soon as it can.
        subscribe(self.node, TransitionEvent, f'{node_name}/transition_event',
                  lambda msg, ep=endpoint: self._on_transition(ep, msg), volatile_qos(),
                  callback_group=self._group)

    @staticmethod
    def _on_transition(endpoint: Endpoint, msg: TransitionEvent) -> None:
        if msg.goal_state.id == State.PRIMARY_STATE_ACTIVE:
            endpoint.quarantined_until = 0.0
            endpoint.activated.set()

    def wait_active(self, endpoint: Endpoint, timeout: float) -> bool:
        """
        Wait until ``endpoint``'s simulator is active again, at most ``timeout`` s.

        Its activation event says so at once, but the transition events are volatile:
        a restarted process's can go out before this node has matched its new
        publisher, and the retry then waited the whole set_aside (150 s in a CI run).
        So every ACTIVE_PROBE s it is asked as well: only an active simulator answers
        ``sim/describe`` with success. Returns whether it was found active.
        """
        deadline = time.monotonic() + timeout
        while True:
            left = deadline - time.monotonic()
            if endpoint.activated.wait(max(0.0, min(ACTIVE_PROBE, left))):
                return True
            if self._given_up() or time.monotonic() >= deadline:
                return False
            if endpoint.describe.service_is_ready():
                try:
                    answer = answer_within(endpoint.describe, Trigger.Request(), ACTIVE_PROBE,
                                           give_up=self._given_up)
                except TimeoutError:         # GaveUp too
                    continue
                if answer is not None and answer.success:
                    return True

    def _latest_quarantine_end(self) -> float:
        return max(ep.quarantined_until for ep in self.endpoints)

    def _remember_spec(self, state_id: int, spec: str) -> None:
        if spec:
            self._specs[int(state_id)] = spec
            while len(self._specs) > 256:
                self._specs.pop(next(iter(self._specs)))

    # -- features -------------------------------------------------------------------------
    def latest_features(self, state_id: int | None = None,
                        timeout: float | None = None) -> Features:
        """Return the Features message of ``state_id`` (None: whatever is latest)."""
        return self._wait_features(state_id, timeout)

    def _on_features(self, msg: Features) -> None:
        with self._cond:
            self._latest = msg
            self._features[int(msg.state_id)] = msg
            while len(self._features) > 256:   # bounded: old states are not asked for again
                self._features.pop(next(iter(self._features)))
            self._cond.notify_all()

    def abort_waits(self) -> None:
        """End every wait for Features now and from here on (the node is stopping)."""
        with self._cond:
            self._aborted = True
            self._cond.notify_all()

    def _wait_features(self, state_id: int | None, timeout: float | None = None) -> Features:
        timeout = self.features_timeout if timeout is None else timeout
        with self._cond:
            ok = self._cond.wait_for(
                lambda: self._aborted or ((self._latest is not None) if state_id is None
                                          else (state_id in self._features)),
                timeout=timeout)
            if self._aborted:
                raise NodeStopping(f'no Features for state {state_id}: the node is stopping')
            if not ok:
                raise SimulatorUnavailable(f'no Features for state {state_id} within {timeout} s')
            return self._latest if state_id is None else self._features[state_id]

    @staticmethod
    def _vector(msg: Features) -> np.ndarray:
        if len(msg.vector) == 0:
            raise ValueError(f'Features of state {msg.state_id} carry an empty vector')
        return np.asarray(msg.vector, dtype=np.float32)

    def _outcome(self, state_id: int, action: int, answer, commit: bool) -> Outcome:
        # A simulator serving another action set would have its outcomes stored under
        # the wrong action: refuse instead of mislabelling.
        expected = self.action_names[int(action)]
        if answer.action_name and answer.action_name != expected:
            raise ValueError(f'action set mismatch: action {action} is {expected!r} here, '
                             f'the simulator ran {answer.action_name!r}')
        return Outcome(state_id=int(state_id), action=int(action), reward=float(answer.reward),
                       boxes_unloaded=int(answer.boxes_unloaded),
                       boxes_dropped=int(answer.boxes_dropped),
                       damage=float(answer.damage), next_state_id=int(answer.next_state_id),
                       trailer_empty=bool(answer.trailer_empty), committed=commit,
                       wall_seconds=float(answer.wall_seconds))

    def _given_up(self) -> str | None:
        return self.give_up() if self.give_up is not None else None

    def _call_primary(self, client, request, what: str):
        """Make a call only the primary can serve (it moves or resets the episode's world)."""
        last = ''
        for attempt in range(1 + self.retries):
            self.calls += 1
            self.primary.activated.clear()
            restarting = False
            if not client.wait_for_service(timeout_sec=min(self.timeout, 30.0)):
                last = f'{what} service {client.srv_name} not available'
            else:
                try:
                    restarted = when_restarted(self.node, client)
                    answer = answer_within(client, request, self.timeout,
                                           give_up=lambda: self._given_up() or restarted())
                except GaveUp as exc:
                    if self._given_up():
                        raise SimulatorUnavailable(f'{what} given up: {exc}') from None
                    last, restarting = str(exc), True
                except TimeoutError:
                    last = f'no {what} answer within {self.timeout} s'
                else:
                    if answer is not None and (
                            answer.success or not simulator_cannot_serve(answer.message)):
                        return answer
                    last = answer.message if answer is not None else 'empty answer'
                    restarting = last.startswith(SIMULATOR_INACTIVE)
            self.failures += 1
            self.primary.failures += 1
            self.primary.last_error = last
            self.node.get_logger().warning(f'{what} attempt {attempt + 1} failed: {last}')
            if attempt < self.retries:
                # A restarted or inactive primary is activated again soon (a lifecycle
                # manager's bring_back): try again once it is, within set_aside s.
                if restarting:
                    self.wait_active(self.primary, self.quarantine)
                else:
                    self.primary.activated.wait(min(1.0, 0.1 * 2 ** attempt))
        raise SimulatorUnavailable(f'{what} failed after {1 + self.retries} attempts: {last}')
