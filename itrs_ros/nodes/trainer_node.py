"""
The ITRS trainer node: the paper's Algorithm 4 behind ROS 2 services.

``itrs/train_step`` (itrs_msgs/srv/TrainStep) runs k iterations of the loop in
``itrs_ros.core.itrs``: for each state it simulates, through the simulator node's
``sim/simulate``, only the actions NUSE selects (none when the state's leaf is
resolved), then the transition, and retrains. Every outcome is committed to the SQLite
store before the loop goes on and is then published on ``itrs/outcomes``
(itrs_msgs/Outcome); a restarted trainer resumes from the store. After a step the
policy is written atomically and announced on ``itrs/policy_updated`` (std_msgs/String,
the file's path, transient-local). ``itrs/status`` and ``itrs/reset_dataset``
(std_srvs/Trigger) report and clear the dataset.

Simulator calls have timeouts and retries (RosSimulator); a step that fails answers
success=false, and the next step resumes from what was stored.

It is a managed (lifecycle) node: its ITRS settings, store and policy file are read at
each configure transition; while it is not active it refuses steps, and a step
running when it is deactivated ends after its current iteration.
"""

from __future__ import annotations

# First, so that a stop signal during the imports below ends the process cleanly.
from itrs_ros.nodes import early_stop  # noqa: F401, I202

from dataclasses import asdict  # noqa: I100  (after early_stop, on purpose)
import json
import os
from pathlib import Path
import sqlite3
import threading
import time

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from itrs_msgs.action import Train
from itrs_msgs.msg import Outcome as OutcomeMsg
from itrs_msgs.srv import TrainStep
from itrs_ros.core.itrs import ITRSConfig, METHODS, Trainer
from itrs_ros.core.settings import values_from
from itrs_ros.core.store import Store
from itrs_ros.nodes.doubled_servers import DoubledServers, DUPLICATE_GRACE
from itrs_ros.nodes.goals import end_goal, goal_server, tell
from itrs_ros.nodes.managed import AUTOSTART, ManagedNode
from itrs_ros.nodes.node_main import run_node
from itrs_ros.nodes.ros_common import (advertise, EVENT_DEPTH, event_qos, fill_outcome,
                                       key_values, latched_qos, Param, params_of,
                                       volatile_qos)
from itrs_ros.nodes.simulator_client import RosSimulator, SimulatorUnavailable
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.lifecycle import TransitionCallbackReturn
from std_msgs.msg import String
from std_srvs.srv import Trigger

# Read once, as the node starts: the pool it talks to.
FIXED_PARAMS = [
    Param('actions', [], "the simulator's action set, in its order (empty: take the "
          "simulator's; a simulator serving another set is refused)"),
    Param('features_topic', 'perception/features', 'Features topic of the current state'),
    Param('simulators', [],
          'namespaces of further simulator nodes (a pool), e.g. [/sim_1, /sim_2]'),
    Param('discover_simulators', False, 'also use every node found serving <ns>/sim/simulate'),
]
# Read at each configure transition (settable while the node is unconfigured).
PARAMS = [
    Param('store_path', 'runs/itrs_store.sqlite', 'SQLite store of every simulator outcome'),
    Param('policy_path', 'runs/policy.json', 'policy file written after every step'),
    Param('method', 'itrs', f'which actions to simulate: one of {", ".join(METHODS)}'),
    # every ITRSConfig setting, with the config's own names, ranges and descriptions
    *params_of(ITRSConfig),
    Param('simulate_timeout', 300.0, 'seconds to wait for one Simulate answer', 0.1, 86400.0),
    Param('retries', 2, 'retries of a Simulate call that timed out or failed', 0, 100),
    Param('set_aside', 30.0, 'seconds a simulator of the pool is set aside after a call that '
          'timed out, failed, or found it inactive', 0.0, 86400.0),
    Param('max_iterations_per_step', 1000, 'largest TrainStep request accepted', 1, 1000000),
    DUPLICATE_GRACE,
]


def _written_off(exc: Exception) -> Exception | str:
    """Say what a failed write (a full disk, a file size limit, an I/O error) means."""
    if isinstance(exc, sqlite3.Error):
        what = f'the store could not be written ({exc})'
    elif isinstance(exc, OSError) and not isinstance(exc, (TimeoutError, SimulatorUnavailable)):
        what = f'a file could not be written ({exc})'
    else:
        return exc
    return f'{what}: what the store held before is kept, and the next step goes on from it'


class PublishingStore(Store):
    """The store, plus a listener told of every outcome once it is on disk."""

    listener = None

    def add_outcome(self, outcome, kind, meta=None):
        row = super().add_outcome(outcome, kind, meta)
        if self.listener is not None:
            self.listener(outcome, row)
        return row


class TrainerNode(ManagedNode):
    """
    Algorithm 4 behind TrainStep, over the simulator node(s) and a durable store.

    A managed node: configure opens the store and reads the ITRS settings, activate
    accepts steps, deactivate ends a running step after its current iteration (every
    outcome stays stored), cleanup closes the store. A cleanup and configure with the
    same parameters resume from the store as a restart would.
    """

    role = 'trainer'
    holds_back = 'steps are refused'
    running_ends = 'the running step ends after its current iteration'

    def __init__(self):
        super().__init__('trainer', PARAMS, FIXED_PARAMS)
        p = self.params
        self.config: ITRSConfig | None = None
        self.store_path = Path(p['store_path'])
        self.store: PublishingStore | None = None
        # held while the store is opened or closed (configure, cleanup, reset_dataset) and
        # while status and diagnostics read it from their own threads
        self._store_lock = threading.RLock()
        self.trainer: Trainer | None = None
        self.step_progress: dict | None = None
        self.busy = threading.Lock()
        group = MutuallyExclusiveCallbackGroup()
        self.sim = RosSimulator(self, list(p['actions']), simulators=['', *p['simulators']],
                                features_topic=p['features_topic'],
                                timeout=float(p['simulate_timeout']), retries=int(p['retries']),
                                quarantine=float(p['set_aside']))
        self.outcome_pub = advertise(self, OutcomeMsg, 'itrs/outcomes', event_qos())
        self.policy_pub = advertise(self, String, 'itrs/policy_updated', latched_qos())
        self.diagnostics_pub = advertise(self, DiagnosticArray, '/diagnostics',
                                         volatile_qos())
        self.create_service(TrainStep, 'itrs/train_step', self.on_train_step, callback_group=group)
        self.train_action = goal_server(self, Train, 'itrs/train', self.execute_train,
                                        self.refuse_train_goal)
        self.create_service(Trigger, 'itrs/status', self.on_status,
                            callback_group=MutuallyExclusiveCallbackGroup())
        self.create_service(Trigger, 'itrs/reset_dataset', self.on_reset_dataset,
                            callback_group=group)
        self._pool_up: dict[str, bool] = {}
        self.doubled = DoubledServers(self, lambda: self.params['duplicate_grace'], 'steps')
        # (store path, row id of the newest stored outcome this process has published)
        self._published: tuple[object, int] = (None, 0)
        self.create_timer(1.0, self.watch_pool, callback_group=MutuallyExclusiveCallbackGroup())
        self.autostart()

    # -- lifecycle transitions -----------------------------------------------------------
    def configure(self) -> None:
        p = self.params
        if p['method'] not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {p['method']!r}")
        self.config = ITRSConfig(**values_from(ITRSConfig, p))
        self.sim.timeout, self.sim.retries = float(p['simulate_timeout']), int(p['retries'])
        self.sim.quarantine = float(p['set_aside'])
        self.store_path = Path(p['store_path'])
        self.store_path.parent.mkdir(parents=True, exist_ok=True)
        with self._store_lock:
            self.store = self._open_store()
        self.trainer = None                  # the next step resumes from the store

    def release(self) -> None:
        self.trainer = None
        with self._store_lock:
            if self.store is not None:
                self.store.close()
                self.store = None

    def on_activate(self, state):
        result = super().on_activate(state)
        self.get_logger().info(
            f'ready: store {self.store_path} holds {self.store.count_outcomes()} outcomes')
        return result

    def work_running(self) -> bool:
        return self.busy.locked()

    def on_cleanup(self, state):
        if self.work_running():
            # its last iteration is still storing what it simulated
            self.get_logger().warning('cleanup refused: a train step is still running')
            return TransitionCallbackReturn.FAILURE
        return super().on_cleanup(state)

    def watch_pool(self) -> None:
        """
        Find new simulators and the nodes behind them; log when one comes up or goes away.

        New ones come with ``discover_simulators``. Publishes the pool's and the
        training's health on ``/diagnostics`` once a second.
        """
        if self.params['discover_simulators']:
            self.sim.discover_simulators()
        self.sim.find_simulator_nodes()
        for ep in self.sim.endpoints:
            up = ep.simulate.service_is_ready()
            if self._pool_up.get(ep.namespace) != up:
                self._pool_up[ep.namespace] = up
                state = 'up' if up else 'gone'
                self.get_logger().info(f'simulator {ep.namespace or "/"} is {state}')
            self.doubled.watch(ep.simulate.srv_name)
        tell(self, lambda: self.diagnostics_pub.publish(self.diagnostics()))

    def diagnostics(self) -> DiagnosticArray:
        """Return one status per simulator of the pool, and one for the training."""
        now = time.monotonic()
        msg = DiagnosticArray()
        msg.header.stamp = self.get_clock().now().to_msg()
        for ep in self.sim.endpoints:
            namespace = ep.namespace or '/'
            doubled = self.doubled.status(ep.simulate.srv_name)
            if not self._pool_up.get(ep.namespace, False):
                level, text = DiagnosticStatus.ERROR, 'no sim/simulate service'
            elif doubled is not None:
                refused, text = doubled
                level = DiagnosticStatus.ERROR if refused else DiagnosticStatus.WARN
            elif ep.quarantined_until > now:
                level, text = DiagnosticStatus.WARN, (
                    f'set aside for {ep.quarantined_until - now:.0f} s more: {ep.last_error}')
            else:
                level, text = DiagnosticStatus.OK, 'serving'
            msg.status.append(DiagnosticStatus(
                level=level, name=f'{self.get_name()}: simulator {namespace}', message=text,
                hardware_id=namespace, values=key_values(
                    served=ep.served, failures=ep.failures, sim_seconds=round(ep.seconds, 3))))
        step = self.step_progress
        trainer = self.trainer
        counters = trainer.counters if trainer is not None else None
        with self._store_lock:
            outcomes = self.store.count_outcomes() if self.store is not None else 'unconfigured'
        msg.status.append(DiagnosticStatus(
            level=DiagnosticStatus.OK if self.active else DiagnosticStatus.WARN,
            name=f'{self.get_name()}: training',
            message=(f"step running: {step['iterations_done']} of "
                     f"{step['iterations_requested']} iterations") if step else
            'idle' if self.active else self.lifecycle_label,
            values=key_values(
                outcomes=outcomes,
                physics_runs=counters.physics_runs if counters is not None else 'not started',
                t=trainer.t if trainer is not None else 'not started')))
        return msg

    def _open_store(self) -> PublishingStore:
        store = PublishingStore(self.store_path)
        store.listener = self.publish_outcome
        return store

    def publish_outcome(self, outcome, row: int) -> None:
        """Publish stored outcome ``row`` on itrs/outcomes."""
        msg = OutcomeMsg()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.state_id = int(outcome.state_id)
        msg.action = int(outcome.action)
        msg.action_name = self.sim.action_names[outcome.action]
        msg.committed = bool(outcome.committed)
        fill_outcome(msg, outcome)
        msg.features = self.store.features(int(outcome.state_id)).astype(float).tolist()
        self.outcome_pub.publish(msg)
        self._published = (self.store.path, int(row))

    def _publish_stored(self) -> None:
        """
        Publish the stored outcomes this process has not, the newest EVENT_DEPTH at most.

        itrs/outcomes is transient-local: a recorder that matches late gets the
        publisher's history. A trainer restarted on its store (a respawn) would
        otherwise offer only what it simulated itself, and the bag of a run would lack
        what the process before published. A subscriber that heard the dead one hears
        those outcomes again, the same (state_id, action) with the same values.
        """
        path, last = self._published
        if path != self.store.path:
            last = 0
        rows = [r for r in self.store.outcomes() if r.id > last][-EVENT_DEPTH:]
        for r in rows:
            self.publish_outcome(r.outcome, r.id)
        if rows:
            self.get_logger().info(f'published {len(rows)} stored outcomes on itrs/outcomes '
                                   'for late subscribers')

    def _trainer(self) -> Trainer:
        if self.trainer is None:
            # A fresh loop resets the simulator; a resumed one continues at the stored state.
            self.trainer = Trainer(self.sim, self.store, self.config, method=self.params['method'])
            self._publish_stored()
        return self.trainer

    def _check_iterations(self, iterations: int) -> str | None:
        limit = int(self.params['max_iterations_per_step'])
        if not 1 <= iterations <= limit:
            return f'iterations must be in [1, {limit}], got {iterations}'
        return None

    def _train(self, iterations: int, out, on_iteration=None) -> str:
        """
        Run ``iterations`` iterations, fill ``out`` (a TrainStep response or Train result).

        ``on_iteration(counters_before, trainer, record)`` is called after each
        iteration, once ``step_progress`` counts it; True cancels the rest. Returns why
        the run stopped ('iterations', 'resolved', 'budget', 'max_iterations',
        'cancelled', 'deactivated' or 'failed').
        """
        t0 = time.monotonic()
        with self.busy:
            progress = self.step_progress = {'iterations_requested': iterations,
                                             'iterations_done': 0}
            deactivated = []

            def callback(tr, rec) -> bool:
                progress['iterations_done'] += 1
                if on_iteration is not None and on_iteration(before, tr, rec):
                    return True
                if not self.active:
                    deactivated.append(True)      # end here: the outcomes are stored
                    return True
                return False

            try:
                trainer = self._trainer()
                before = asdict(trainer.counters)
                report = trainer.run(iterations=iterations, callback=callback)
                stopped = report.stopped
                if stopped == 'callback':
                    stopped = 'deactivated' if deactivated else 'cancelled'
                if stopped not in ('iterations', 'cancelled', 'deactivated'):
                    trainer.finish()                 # training is over: publish a full fit
                after = asdict(report.counters)
                policy_id = trainer.make_policy().save_atomic(self.params['policy_path'])
            except (SimulatorUnavailable, ValueError, RuntimeError, sqlite3.Error,
                    OSError) as exc:
                # What was acknowledged is stored; the next step rebuilds the loop from it.
                self.trainer = None
                out.success = False
                exc = _written_off(exc)
                if not self.context.ok():
                    out.message = f'train step ended by the node stopping: {exc}'
                    self.get_logger().info(out.message)
                    return 'failed'
                out.message = f'train step failed: {exc}'
                self.get_logger().error(out.message)
                return 'failed'
            finally:
                self.step_progress = None
        path = String(data=str(Path(self.params['policy_path']).resolve()))
        tell(self, lambda: self.policy_pub.publish(path))
        delta = {k: after[k] - before[k] for k in after}
        out.success = True
        out.message = json.dumps({
            'stopped': stopped, 'policy_id': policy_id, 't': trainer.t, 'totals': after,
            'physics_runs': report.counters.physics_runs, 'simulators': self.sim.stats()})
        out.iterations_done = int(delta['iterations'])
        out.selection_simulations = int(delta['selection_sims'])
        out.transition_simulations = int(delta['transition_sims'])
        out.rejected_actions = int(delta['rejected_actions'])
        out.rejected_states = int(delta['rejected_states'])
        out.dataset_size = int(report.dataset_size)
        out.leaves, out.unresolved_leaves = (int(v) for v in trainer.remaining())
        out.policy_path = str(Path(self.params['policy_path']).resolve())
        out.wall_seconds = float(time.monotonic() - t0)
        if stopped == 'deactivated':
            out.success = False
            out.message = (f'train step ended: the trainer was deactivated after '
                           f'{out.iterations_done} iterations: {out.message}')
        self.get_logger().info(
            f'train step: {out.iterations_done} iterations, '
            f'{delta["selection_sims"] + delta["transition_sims"]} physics runs '
            f'({delta["selection_sims"]} trials + {delta["transition_sims"]} commits), '
            f'{delta["rejected_actions"]} actions rejected, {out.leaves} leaves '
            f'({out.unresolved_leaves} unresolved)')
        return stopped

    def on_train_step(self, request: TrainStep.Request, response: TrainStep.Response):
        problem = (self._check_iterations(request.iterations) or self.refusal()
                   or self.doubled.refusal())
        if problem is not None:
            response.success, response.message = False, problem
            self.get_logger().warning(problem)
            return response
        self._train(int(request.iterations), response)
        return response

    def refuse_train_goal(self, goal: Train.Goal) -> str | None:
        problem = (self._check_iterations(goal.iterations) or self.refusal()
                   or self.doubled.refusal())
        if problem is None and self.busy.locked():
            problem = 'a train step is running'
        return problem

    def execute_train(self, goal_handle) -> Train.Result:
        """Run a Train goal: TrainStep's loop, feedback after each iteration, cancellable."""
        requested = int(goal_handle.request.iterations)
        result = Train.Result()

        def on_iteration(before: dict, trainer: Trainer, rec) -> bool:
            feedback = Train.Feedback(
                iterations_done=self.step_progress['iterations_done'],
                iterations_requested=requested,
                selection_simulations=int(rec.selection_sims - before['selection_sims']),
                transition_simulations=int(rec.transition_sims - before['transition_sims']),
                # the result's dataset_size is the same count (Trainer.dataset_size)
                rejected=bool(rec.rejected), dataset_size=int(trainer.dataset_size()),
                leaves=int(rec.n_leaves), unresolved_leaves=int(rec.remaining_leaves))
            if not tell(self, lambda: goal_handle.publish_feedback(feedback)):
                return True                  # the node is stopping: end after this iteration
            return goal_handle.is_cancel_requested

        stopped = self._train(requested, result, on_iteration)
        end_goal(self, goal_handle, {'cancelled': 'cancelled', 'failed': 'failed',
                                     'deactivated': 'failed'}.get(stopped, 'succeeded'))
        return result

    def on_status(self, request, response):
        with self._store_lock:
            return self._status(response)

    def _status(self, response):
        trainer = self.trainer
        if self.store is None:
            return self._unconfigured(response)
        status = {'lifecycle': self.lifecycle_label,
                  'store_path': str(self.store_path.resolve()),
                  'outcomes': self.store.count_outcomes(), 'states': self.store.n_states(),
                  'method': self.params['method'],
                  'config': self.config.to_dict(), 'busy': self.busy.locked(),
                  # the running TrainStep's or Train goal's iterations, None between steps
                  'step': dict(self.step_progress) if self.step_progress else None,
                  'simulator_calls': self.sim.calls, 'simulator_failures': self.sim.failures,
                  'simulators': self.sim.stats()}
        if trainer is not None:
            leaves, left = trainer.remaining()
            # physics_runs: every first run of a (state, action) pair, trial or commit
            status.update(t=trainer.t, counters=asdict(trainer.counters),
                          physics_runs=trainer.counters.physics_runs, leaves=leaves,
                          unresolved_leaves=left)
        response.success, response.message = True, json.dumps(status)
        return response

    def on_reset_dataset(self, request, response):
        with self.busy, self._store_lock:
            if self.store is None:
                return self._unconfigured(response)
            self.trainer = None
            self.store.close()
            for suffix in ('', '-wal', '-shm'):
                path = Path(str(self.store_path) + suffix)
                if path.exists():
                    os.unlink(path)
            self.store = self._open_store()
        response.success, response.message = True, f'store {self.store_path} emptied'
        self.get_logger().warning(response.message)
        return response

    def _unconfigured(self, response):
        """Answer success=false: there is no store before configure, or after cleanup."""
        response.success = False
        response.message = f'the trainer is {self.lifecycle_label}: configure it first'
        return response

    def abort_waits(self) -> None:
        """End the simulator client's waits for Features (called while the node stops)."""
        if getattr(self, 'sim', None) is not None:
            self.sim.abort_waits()


def main(argv=None) -> int:
    from itrs_ros.nodes.dispatch_executor import DispatchExecutor
    return run_node(TrainerNode, prog='trainer', argv=argv,
                    description='ITRS trainer node: TrainStep runs Algorithm 4 over the '
                                'simulator node.',
                    parameters=[p.help_row() for p in [*FIXED_PARAMS, *PARAMS, AUTOSTART]],
                    executor_factory=lambda: DispatchExecutor(num_threads=4))
