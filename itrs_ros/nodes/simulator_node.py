"""
The simulator node: one Simulator backend behind ROS 2.

Publishes the current state's VoxelGrid on ``sim/voxel_grid`` (reliable,
transient-local: a late subscriber gets the latest grid), and its OCCUPIED voxels as a
``sensor_msgs/PointCloud2`` on ``sim/occupied_voxels`` for RViz and Foxglove (built
only while someone subscribes); backends without a voxel grid (the synthetic problem)
publish their Features on ``sim/features`` instead.
Serves ``sim/simulate`` (itrs_msgs/srv/Simulate) and ``sim/reset`` (itrs_msgs/srv/Reset).
A bad request gets success=false and a message; the node keeps serving. A second
simulator in the same namespace is found by counting the servers of ``sim/simulate``:
past ``duplicate_grace`` both refuse Simulate and Reset, since each would run every
request in its own world.

It is a managed (lifecycle) node: ``ros2 lifecycle set /simulator deactivate`` takes it
out of a pool without stopping the process, and cleanup, a parameter change, configure
and activate give it another world. While it is not active every request is answered
success=false with a message that starts ``simulator inactive``.
"""

from __future__ import annotations

# First, so that a stop signal during the imports below ends the process cleanly.
from itrs_ros.nodes import early_stop  # noqa: F401, I202

from collections import OrderedDict  # noqa: I100  (after early_stop, on purpose)
import json
import time

from diagnostic_msgs.msg import DiagnosticArray
from itrs_msgs.msg import Features, VoxelGrid
from itrs_msgs.srv import Reset, Simulate
from itrs_ros.core.simulator import (BoxPoses, OutcomeAdoption, PhysicsCount, Restorable,
                                     StateSpecs, VoxelSource)
from itrs_ros.nodes.backends import BACKENDS, make_backend
from itrs_ros.nodes.doubled_servers import DoubledServers, DUPLICATE_GRACE
from itrs_ros.nodes.goals import tell
from itrs_ros.nodes.managed import AUTOSTART, ManagedNode
from itrs_ros.nodes.node_main import run_node
from itrs_ros.nodes.ros_common import (advertise, diagnostic_array, fill_outcome, latched_qos,
                                       Param, publish_status, SIMULATOR_FAILURE,
                                       SIMULATOR_INACTIVE, status_name)
from itrs_ros.nodes.sim_health import RunLog
from itrs_ros.nodes.simulator_client import simulate_service
from itrs_ros.nodes.visual_geometry import box_shapes, occupied_points
from itrs_ros.nodes.visuals import marker_array, point_cloud, VisualTopic
import numpy as np
from sensor_msgs.msg import PointCloud2
from sim_bridge.trailer import N_BOXES_MAX, N_BOXES_MIN
from std_srvs.srv import Trigger
from visualization_msgs.msg import MarkerArray

# TrailerSimulator checks 0.01 <= voxel_size <= 0.5 m in its constructor;
# test_sim_params.py holds the two to the same bounds.
VOXEL_SIZE_MIN = 0.01
VOXEL_SIZE_MAX = 0.5

PARAMS = [
    Param('backend', 'trailer', f'simulator backend: one of {", ".join(BACKENDS)}'),
    Param('seed', 0, 'seed of the first trailer (Reset picks later ones)', 0, 2**31 - 1),
    Param('n_boxes', 300, 'boxes in a new trailer', N_BOXES_MIN, N_BOXES_MAX),
    Param('actions', ['pick', 'sweep'], 'action set, by name (trailer backend)'),
    Param('voxel_size', 0.05, 'voxel edge length of the published grid [m]',
          VOXEL_SIZE_MIN, VOXEL_SIZE_MAX),
    Param('trailer_depth', 0.0, 'fixed trailer depth [m] so depth features mean the same in '
                                'every trailer (0: the pile depth + 1.7 m)', 0.0, 100.0),
    Param('fallen_fraction', 0.05, "up to this share of a new trailer's boxes lie fallen in "
                                   'front of the wall (trailer backend)', 0.0, 0.5),
    Param('fallen_max', 6, 'and at most this many', 1, 1000),
    Param('fallen_zone', 1.2, 'metres of floor in front of the wall that the fallen boxes share',
          0.3, 3.0),
    Param('fallen_stacked', 0.0,
          'share of the fallen boxes lying on another one (a collapsed front)', 0.0, 0.5),
    Param('replay_path', '', 'store file of the oracle table (replay backend)'),
    Param('frame_id', 'trailer', 'frame of the published grids'),
    DUPLICATE_GRACE,
]


def grid_message(occupancy: np.ndarray, resolution: float, origin, state_id: int,
                 frame_id: str, stamp) -> VoxelGrid:
    msg = VoxelGrid()
    msg.header.frame_id = frame_id
    msg.header.stamp = stamp
    msg.state_id = int(state_id)
    msg.resolution = float(resolution)
    msg.origin.x, msg.origin.y, msg.origin.z = (float(v) for v in origin)
    msg.size_x, msg.size_y, msg.size_z = (int(v) for v in occupancy.shape)
    msg.encoding = VoxelGrid.ENCODING_OCCUPANCY_U8
    msg.data = np.ascontiguousarray(occupancy, dtype=np.uint8).tobytes()  # bytes: fast path
    return msg


def box_markers_of(backend: BoxPoses, state_id: int):
    """Return the boxes of ``state_id`` as Shapes (their poses in the grid's frame)."""
    record = backend.record(state_id)
    sizes = backend.trailer(state_id).sizes[record.ids]
    return box_shapes(record.ids, record.positions, record.orientations, sizes)


class SimulatorNode(ManagedNode):
    """
    One Simulator backend behind the graph's topics and services: a managed node.

    configure builds the backend from the parameters (a PyBullet trailer settles for
    seconds), activate publishes its state and serves, deactivate stops serving (a pool
    sets the simulator aside), cleanup releases the backend; the world's parameters can
    be changed only while it is unconfigured. With ``autostart`` (the default) it
    configures and activates itself as it starts.
    """

    role = 'simulator'
    holds_back = 'Simulate, Reset and describe are refused'

    def __init__(self, backend=None):
        """
        Build the node; with ``autostart``, configure and activate it.

        ``backend``: a ready Simulator to serve at the first configure instead of
        building one from the parameters (benchmarks and embedding applications).
        """
        super().__init__('simulator', PARAMS)
        self._given_backend = backend
        self.backend = None
        self.has_grid = False
        self.published: OrderedDict[int, None] = OrderedDict()   # recent current states
        self.grid_pub = self.features_pub = self.cloud = self.boxes = None
        self.create_service(Simulate, 'sim/simulate', self.on_simulate)
        self.create_service(Reset, 'sim/reset', self.on_reset)
        self.create_service(Trigger, 'sim/describe', self.on_describe)
        # a twin in this namespace: both would answer every request, from two worlds
        self.doubled = DoubledServers(self, lambda: self.params['duplicate_grace'],
                                      'Simulate and Reset requests')
        self.doubled.watch_every(simulate_service(self))
        self._runs_before = 0
        self.run_log = RunLog()
        self.diagnostics_pub = publish_status(self, self.health)
        self.autostart()

    # -- lifecycle transitions -----------------------------------------------------------
    def configure(self) -> None:
        """Build the backend from the parameters in force and reset it to ``seed``."""
        p = self.params
        backend, self._given_backend = self._given_backend, None
        if backend is None:
            backend = self.build_backend(int(p['seed']), int(p['n_boxes']))
        self.backend = backend
        self._runs_before = 0
        backend.reset(int(p['seed']))
        self.has_grid = isinstance(backend, VoxelSource)
        self.published.clear()
        # Publishers live from configure to cleanup, so a subscriber that comes after a
        # reconfiguration finds only the new world's states in their history.
        self.grid_pub = advertise(self, VoxelGrid, 'sim/voxel_grid', latched_qos())
        self.features_pub = advertise(self, Features, 'sim/features', latched_qos())
        self.cloud = VisualTopic(self, PointCloud2, 'sim/occupied_voxels', latched_qos())
        self.boxes = VisualTopic(self, MarkerArray, 'sim/boxes', latched_qos())
        self.get_logger().info(f"configured: backend={p['backend']} "
                               f'actions={list(backend.action_names)}')

    def release(self) -> None:
        """Withdraw the topics and close the backend (the PyBullet client)."""
        for topic in (self.cloud, self.boxes):
            if topic is not None:
                self.destroy_publisher(topic.publisher)
        for pub in (self.grid_pub, self.features_pub):
            if pub is not None:
                self.destroy_publisher(pub)
        self.grid_pub = self.features_pub = self.cloud = self.boxes = None
        backend, self.backend = self.backend, None
        close = getattr(backend, 'close', None)
        if close is not None:
            close()

    def on_activate(self, state):
        result = super().on_activate(state)
        # a late subscriber gets the state served from now on
        self.publish_state()
        self.get_logger().info(
            f"ready: backend={self.params['backend']} actions={list(self.backend.action_names)} "
            f'state_id={self.backend.state_id}')
        return result

    def _refuse_unless_active(self, response, what: str):
        """Answer ``response`` with success=false unless the node serves; None if it does."""
        if self.active:
            return None
        response.success = False
        response.message = (f'{SIMULATOR_INACTIVE}: lifecycle state {self.lifecycle_label}; '
                            f'{what} is served only while active')
        return response

    def _refuse_if_doubled(self, response, what: str):
        """Answer ``response`` with success=false while a twin serves this namespace too."""
        why = self.doubled.refusal()
        if why is None:
            return None
        self.get_logger().warning(f'{what} refused: {why}', throttle_duration_sec=10.0)
        response.success, response.message = False, why
        return response

    def build_backend(self, seed: int, n_boxes: int):
        p = self.params
        return make_backend(p['backend'], seed=seed, n_boxes=n_boxes, actions=list(p['actions']),
                            voxel_size=float(p['voxel_size']), replay_path=p['replay_path'],
                            trailer_depth=float(p['trailer_depth']),
                            trailer={'fallen_fraction_max': float(p['fallen_fraction']),
                                     'fallen_max': int(p['fallen_max']),
                                     'fallen_zone': float(p['fallen_zone']),
                                     'fallen_stacked': float(p['fallen_stacked'])})

    def publish_state(self) -> None:
        self.published[int(self.backend.state_id)] = None
        while len(self.published) > 4096:
            self.published.popitem(last=False)
        stamp = self.get_clock().now().to_msg()
        if self.has_grid:
            occupancy, resolution, origin = self.backend.voxel_grid()
            grid = grid_message(occupancy, resolution, origin, self.backend.state_id,
                                self.params['frame_id'], stamp)
            self.grid_pub.publish(grid)
            key = (grid.state_id, stamp.sec, stamp.nanosec)
            self.cloud.offer(key, lambda: point_cloud(
                occupied_points(occupancy, resolution, origin), grid.header))
            if isinstance(self.backend, BoxPoses):
                self.boxes.offer(key, lambda b=self.backend, s=grid.state_id: marker_array(
                    box_markers_of(b, s), grid.header, 'boxes'))
        else:
            msg = Features()
            msg.header.frame_id = self.params['frame_id']
            msg.header.stamp = stamp
            msg.state_id = int(self.backend.state_id)
            msg.vector = np.asarray(self.backend.observe(), dtype=np.float32).tolist()
            msg.occupied_fraction = 0.0 if self.backend.done else 1.0
            self.features_pub.publish(msg)

    # -- services ---------------------------------------------------------------------------
    def on_simulate(self, request: Simulate.Request, response: Simulate.Response):
        if (self._refuse_unless_active(response, 'Simulate')
                or self._refuse_if_doubled(response, 'Simulate')):
            return response
        names = list(self.backend.action_names)
        if not 0 <= request.action < len(names):
            return self._reject(response, f'unknown action {request.action}: the action set is '
                                          f'{dict(enumerate(names))}')
        t0 = time.monotonic()
        runs_before, outcome = self.physics_runs(), None
        self.run_log.start(names[request.action], request.state_id, request.commit)
        self.publish_health()
        try:
            if request.state_spec and isinstance(self.backend, StateSpecs):
                self.backend.load_state_spec(request.state_spec)
            elif (request.state_id != self.backend.state_id and request.state_id in self.published
                  and isinstance(self.backend, Restorable)):
                # A backend that can return to a state (the synthetic problem): a client
                # resuming after a crash asks for the state it last knew.
                self.backend.restore(int(request.state_id))
            if request.adopt_spec and request.commit and isinstance(self.backend, OutcomeAdoption):
                self.backend.adopt_outcome(request.adopt_spec)     # the commit then reuses it
            outcome = self.backend.simulate(int(request.state_id), int(request.action),
                                            commit=bool(request.commit))
        except ValueError as exc:
            return self._reject(response, str(exc))
        except Exception as exc:  # a backend failure must not take the node down
            self.get_logger().error(f'simulation failed: {exc!r}')
            return self._reject(response, f'{SIMULATOR_FAILURE}: {exc!r}')
        finally:
            ran = runs_before is not None and self.physics_runs() > runs_before
            self.run_log.end(outcome is not None,
                             outcome.wall_seconds if ran and outcome is not None else None)
            self.publish_health()
        response.success = True
        response.message = 'ok'
        fill_outcome(response, outcome)
        response.action_name = names[request.action]
        response.wall_seconds = float(time.monotonic() - t0)
        if isinstance(self.backend, StateSpecs) and request.commit:
            # the spec lets any simulator of a pool rebuild the new state
            response.next_state_spec = self.backend.state_spec(self.backend.state_id)
        elif isinstance(self.backend, OutcomeAdoption):
            # a trial's outcome, which the pool's primary can adopt instead of re-running
            response.next_state_spec = self.backend.outcome_spec(int(request.state_id),
                                                                 int(request.action))
        if request.commit:
            self.publish_state()
        return response

    def on_reset(self, request: Reset.Request, response: Reset.Response):
        if (self._refuse_unless_active(response, 'Reset')
                or self._refuse_if_doubled(response, 'Reset')):
            return response
        try:
            if request.state_spec:
                if not isinstance(self.backend, StateSpecs):
                    raise ValueError(f"the {self.params['backend']!r} backend takes no state "
                                     'spec')
                state_id = self.backend.load_state_spec(request.state_spec, make_current=True)
            else:
                if request.n_boxes and request.n_boxes != self.params['n_boxes']:
                    if self.params['backend'] != 'trailer':
                        raise ValueError('n_boxes applies to the trailer backend only, not '
                                         f"{self.params['backend']!r}")
                    backend = self.build_backend(int(request.seed), int(request.n_boxes))
                    # the node's count goes on across the new trailer's world
                    self._runs_before = self.physics_runs() or 0
                    self.backend = backend
                    # only once the new trailer exists
                    self.params['n_boxes'] = int(request.n_boxes)
                state_id = self.backend.reset(int(request.seed))
        except ValueError as exc:
            response.success, response.message = False, str(exc)
            self.get_logger().warning(f'reset rejected: {exc}')
            return response
        except Exception as exc:  # a backend failure must not take the node down
            self.get_logger().error(f'reset failed: {exc!r}')
            response.success, response.message = False, f'{SIMULATOR_FAILURE}: {exc!r}'
            return response
        response.success, response.message = True, 'ok'
        response.state_id = int(state_id)
        response.n_boxes = int(getattr(self.backend, 'n_boxes', 0) or 0)
        response.trailer_empty = bool(self.backend.done)
        if isinstance(self.backend, StateSpecs):
            response.state_spec = self.backend.state_spec(int(state_id))
        self.publish_state()
        return response

    def on_describe(self, request, response):
        """Answer what this simulator serves, so clients take the action set from it."""
        if self._refuse_unless_active(response, 'describe'):
            return response
        # physics_runs lets a client check the trainer's count against the simulator's
        response.success = True
        response.message = json.dumps({'action_names': list(self.backend.action_names),
                                       'backend': self.params['backend'],
                                       'state_id': int(self.backend.state_id),
                                       'physics_runs': self.physics_runs()})
        return response

    def physics_runs(self) -> int | None:
        """Return the actions run in physics since configure; None if the backend has no count."""
        if not isinstance(self.backend, PhysicsCount):
            return None
        return self._runs_before + self.backend.physics_runs

    def health(self) -> DiagnosticArray:
        """Return this simulator's status (sim_health.RunLog)."""
        configured = self.backend is not None
        return diagnostic_array(self, [self.run_log.status(
            status_name(self, 'physics'), self.params['backend'], self.lifecycle_label,
            self.active and configured, int(self.backend.state_id) if configured else None,
            self.physics_runs())])

    def publish_health(self) -> None:
        """Publish the status now, if someone subscribes: a request starts or ends."""
        def send() -> None:
            if self.diagnostics_pub.get_subscription_count() > 0:
                self.diagnostics_pub.publish(self.health())
        tell(self, send)      # a stop may have shut the context down

    def _reject(self, response, message: str):
        self.get_logger().warning(f'simulate rejected: {message}')
        response.success = False
        response.message = message
        return response


def main(argv=None) -> int:
    return run_node(SimulatorNode, prog='simulator', argv=argv,
                    description='Simulator node: VoxelGrid publisher, Simulate and Reset '
                                'services.',
                    parameters=[p.help_row() for p in PARAMS + [AUTOSTART]])
