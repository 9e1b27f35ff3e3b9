"""
The simulator and perception nodes over real DDS.

Round trips, grids in and features out, and bad input answered without taking the
node down.
"""

import re

import numpy as np
import pytest
from std_srvs.srv import Trigger

pytestmark = pytest.mark.ros


def _latest(ros_client, msg_type, topic, predicate=lambda m: True, timeout=30.0):
    from itrs_ros.nodes.ros_common import latched_qos
    got = []
    sub = ros_client.node.create_subscription(msg_type, topic,
                                              lambda m: got.append(m) if predicate(m) else None,
                                              latched_qos())
    try:
        assert ros_client.spin_until(lambda: bool(got), timeout), \
            f'nothing on {topic} within {timeout} s'
        return got[-1]
    finally:
        ros_client.node.destroy_subscription(sub)


@pytest.fixture
def synthetic_sim(procs):
    proc = procs.start(['simulator', '--ros-args', '-p', 'backend:=synthetic', '-p', 'seed:=5'],
                       name='sim')
    proc.wait_for('ready', timeout=60)
    return proc


def test_simulate_trial_commit_and_reset_round_trips(synthetic_sim, ros_client):
    from itrs_msgs.msg import Features
    from itrs_msgs.srv import Reset, Simulate
    from itrs_ros.core.synthetic import SyntheticProblem

    first = _latest(ros_client, Features, 'sim/features')
    truth = SyntheticProblem(seed=5)
    truth.reset(5)
    assert first.state_id == truth.state_id
    assert np.array_equal(np.asarray(first.vector), truth.observe())

    simulate = ros_client.node.create_client(Simulate, 'sim/simulate')
    trial = ros_client.call(simulate, Simulate.Request(state_id=first.state_id, action=1,
                                                       commit=False))
    assert trial.success, trial.message
    assert trial.reward == pytest.approx(truth.reward_of(first.state_id, 1))
    again = ros_client.call(simulate, Simulate.Request(state_id=first.state_id, action=1,
                                                       commit=False))
    assert again.success and again.reward == trial.reward   # a trial left the state as it was

    moved = ros_client.call(simulate, Simulate.Request(state_id=first.state_id, action=0,
                                                       commit=True))
    assert moved.success and moved.next_state_id != first.state_id
    nxt = _latest(ros_client, Features, 'sim/features',
                  lambda m: m.state_id == moved.next_state_id)
    assert len(nxt.vector) == 50

    reset = ros_client.node.create_client(Reset, 'sim/reset')
    answer = ros_client.call(reset, Reset.Request(seed=9))
    assert answer.success, answer.message
    truth.reset(9)
    assert answer.state_id == truth.state_id
    _latest(ros_client, Features, 'sim/features', lambda m: m.state_id == answer.state_id)

    # back to a state by its spec (a resumed trainer's way): current again, and described
    back = ros_client.call(reset, Reset.Request(seed=1, state_spec=moved.next_state_spec))
    assert back.success and back.state_id == moved.next_state_id, back.message
    _latest(ros_client, Features, 'sim/features', lambda m: m.state_id == moved.next_state_id)


def test_bad_simulate_requests_get_errors_and_the_node_keeps_serving(synthetic_sim, ros_client):
    from itrs_msgs.msg import Features
    from itrs_msgs.srv import Reset, Simulate

    state = _latest(ros_client, Features, 'sim/features').state_id
    simulate = ros_client.node.create_client(Simulate, 'sim/simulate')
    bad_action = ros_client.call(simulate, Simulate.Request(state_id=state, action=7))
    assert not bad_action.success and 'unknown action 7' in bad_action.message
    negative = ros_client.call(simulate, Simulate.Request(state_id=state, action=-1))
    assert not negative.success
    bad_state = ros_client.call(simulate, Simulate.Request(state_id=state + 12345, action=0))
    assert not bad_state.success and str(state + 12345) in bad_state.message
    reset = ros_client.node.create_client(Reset, 'sim/reset')
    bad_reset = ros_client.call(reset, Reset.Request(seed=1, n_boxes=10))
    assert not bad_reset.success and 'n_boxes' in bad_reset.message
    bad_spec = ros_client.call(reset, Reset.Request(state_spec='{"format": "nope"}'))
    assert not bad_spec.success and 'state spec format' in bad_spec.message, bad_spec.message
    good = ros_client.call(simulate, Simulate.Request(state_id=state, action=0))
    assert good.success and 0.0 <= good.reward <= 1.0
    assert synthetic_sim.proc.poll() is None
    assert 'Traceback' not in synthetic_sim.stderr()


def test_a_pybullet_state_spec_that_is_no_state_of_its_trailer_is_refused(procs, ros_client):
    import json

    from itrs_msgs.srv import Simulate
    from ros_harness import tampered_spec

    trailer = ['-p', 'n_boxes:=30', '-p', 'seed:=4']
    sims = [procs.start(['simulator', '--ros-args', *trailer], name='sim'),
            procs.start(['simulator', '--ros-args', *trailer, '-r', '__ns:=/sim_b'],
                        name='sim_b')]
    for sim in sims:
        sim.wait_for('ready', 120)
    state = json.loads(ros_client.request(Trigger, 'sim/describe', Trigger.Request()).message)
    moved = ros_client.request(Simulate, 'sim/simulate', Simulate.Request(
        state_id=state['state_id'], action=0, commit=True), timeout=60)
    assert moved.success, moved.message
    # a pool's second simulator gets a new state this way: one with a NaN pose is refused
    bad = tampered_spec(moved.next_state_spec, 'positions', lambda v: v * np.nan)
    refused = ros_client.request(Simulate, '/sim_b/sim/simulate', Simulate.Request(
        state_id=moved.next_state_id, action=1, state_spec=bad), timeout=60)
    assert not refused.success and 'positions holds a value that is not finite' in \
        refused.message, refused.message
    sims[1].wait_for('simulate rejected: state snapshot field positions', 10)
    good = ros_client.request(Simulate, '/sim_b/sim/simulate', Simulate.Request(
        state_id=moved.next_state_id, action=1, state_spec=moved.next_state_spec), timeout=60)
    assert good.success, good.message
    assert sims[1].proc.poll() is None and 'Traceback' not in sims[1].output()


def test_a_simulator_with_a_twin_in_its_namespace_refuses_until_the_twin_is_gone(
        procs, ros_client):
    from itrs_msgs.msg import Features
    from itrs_msgs.srv import Reset, Simulate

    sims = [procs.start(['simulator', '--ros-args', '-p', 'backend:=synthetic', '-p', 'seed:=5',
                         '-p', 'duplicate_grace:=1.0'], name=name)
            for name in ('sim_a', 'sim_b')]                     # one name and namespace
    for sim in sims:
        sim.wait_for('ready', 60)
    sims[0].wait_for(r'\[ERROR\].*2 nodes serve /sim/simulate.*Simulate and Reset requests '
                     'are refused', 30)
    state = _latest(ros_client, Features, 'sim/features').state_id
    trial = ros_client.request(Simulate, 'sim/simulate', Simulate.Request(state_id=state))
    assert not trial.success and '2 nodes serve /sim/simulate' in trial.message
    assert 'stop all but one' in trial.message
    reset = ros_client.request(Reset, 'sim/reset', Reset.Request(seed=2))
    assert not reset.success and '2 nodes serve /sim/simulate' in reset.message
    assert sims[1].stop() == 0
    sims[0].wait_for('/sim/simulate has one server again', 30)
    trial = ros_client.request(Simulate, 'sim/simulate', Simulate.Request(state_id=state))
    assert trial.success, trial.message
    assert ros_client.request(Reset, 'sim/reset', Reset.Request(seed=2)).success
    assert sims[0].proc.poll() is None and 'Traceback' not in sims[0].output()


def _grid_msg(occupancy, state_id, resolution=0.05, origin=(0.0, 0.0, 0.0),
              encoding='occupancy_u8', data=None):
    from itrs_msgs.msg import VoxelGrid
    msg = VoxelGrid()
    msg.header.frame_id = 'trailer'
    msg.state_id = state_id
    msg.resolution = resolution
    msg.origin.x, msg.origin.y, msg.origin.z = origin
    msg.size_x, msg.size_y, msg.size_z = occupancy.shape
    msg.encoding = encoding
    msg.data = occupancy.tobytes() if data is None else data
    return msg


def _scene():
    """Return a 2.5 x 4 x 2.7 m trailer at 5 cm with one 0.5 m box on the floor, 1 m deep."""
    from itrs_ros.core import perception
    occ = np.zeros((50, 80, 54), dtype=np.uint8)
    occ[20:30, 20:30, 0:10] = perception.OCCUPIED
    occ[20:30, 30:, 0:10] = perception.UNKNOWN       # hidden behind the box's face
    return occ


def test_perception_turns_a_grid_into_the_expected_features(procs, ros_client):
    from itrs_msgs.msg import Features, VoxelGrid
    from itrs_ros.core import perception
    from itrs_ros.nodes.ros_common import latched_qos

    node = procs.start(['perception'], name='perception')
    node.wait_for('ready', timeout=60)
    occ = _scene()
    pub = ros_client.node.create_publisher(VoxelGrid, 'sim/voxel_grid', latched_qos())
    pub.publish(_grid_msg(occ, state_id=42))
    got = _latest(ros_client, Features, 'perception/features', lambda m: m.state_id == 42)
    expected = perception.features_from_grid(occ, 0.05, (0.0, 0.0, 0.0))
    assert (got.depth_rows, got.depth_cols) == (8, 8)
    assert np.allclose(np.asarray(got.depth).reshape(8, 8), expected.depth, atol=1e-6)
    assert got.ehcpbu == pytest.approx(expected.ehcpbu, rel=1e-6)
    assert got.pick_valid == expected.pick_valid
    assert np.allclose(np.asarray(got.vector), perception.feature_vector(expected), atol=1e-6)
    # the box sits in the bottom rows, middle columns: those cells are nearer than empty ones
    depth = np.asarray(got.depth).reshape(8, 8)
    assert depth[-1, 3:5].min() < depth[0, :].min()


def test_perception_rejects_malformed_grids_and_keeps_working(procs, ros_client):
    from itrs_msgs.msg import Features, VoxelGrid
    from itrs_ros.nodes.ros_common import latched_qos

    node = procs.start(['perception'], name='perception')
    node.wait_for('ready', timeout=60)
    pub = ros_client.node.create_publisher(VoxelGrid, 'sim/voxel_grid', latched_qos(depth=5))
    occ = _scene()
    seen = []
    ros_client.node.create_subscription(Features, 'perception/features', seen.append,
                                        latched_qos(depth=5))
    pub.publish(_grid_msg(occ, state_id=1, data=occ.tobytes()[:-7]))          # short by 7 bytes
    node.wait_for(r'rejected VoxelGrid of state 1: data has', timeout=30)
    pub.publish(_grid_msg(occ, state_id=2, encoding='rgb8'))
    node.wait_for(r'rejected VoxelGrid of state 2: unknown encoding', timeout=30)
    bad_values = occ.copy()
    bad_values[0, 0, 0] = 9
    pub.publish(_grid_msg(bad_values, state_id=3))
    node.wait_for(r'rejected VoxelGrid of state 3', timeout=30)
    # its status on /diagnostics says so until a good grid comes
    from diagnostic_msgs.msg import DiagnosticStatus
    from ros_harness import status_values, statuses
    health = statuses(ros_client, 'perception: features')
    assert ros_client.spin_until(lambda: bool(health), 10)
    values = status_values(health[-1])
    assert health[-1].level == DiagnosticStatus.WARN
    assert health[-1].message.startswith('rejected VoxelGrid of state 3'), health[-1].message
    assert (values['rejected'], values['processed']) == ('3', '0'), values
    pub.publish(_grid_msg(occ, state_id=4))
    assert ros_client.spin_until(lambda: any(m.state_id == 4 for m in seen), timeout=30)
    assert not any(m.state_id in (1, 2, 3) for m in seen)
    assert ros_client.spin_until(lambda: health[-1].message == 'processing', 10)
    values = status_values(health[-1])
    assert health[-1].level == DiagnosticStatus.OK and values['last_state_id'] == '4'
    assert (values['rejected'], values['processed']) == ('3', '1')
    assert float(values['grid_ms_median']) > 0
    assert node.proc.poll() is None and 'Traceback' not in node.output()


COLLAPSED = {'fallen_fraction': 0.2, 'fallen_max': 24, 'fallen_zone': 1.6, 'fallen_stacked': 0.3}


@pytest.mark.parametrize('fallen', [{}, COLLAPSED], ids=['plain', 'collapsed_front'])
def test_trailer_grid_reaches_perception_as_the_expected_features(procs, ros_client, fallen):
    """
    Check trailer node -> VoxelGrid -> perception node -> Features end to end.

    They are compared with the same seeded trailer computed in this process
    (determinism across processes).
    """
    from itrs_msgs.msg import Features, VoxelGrid
    from itrs_ros.core import perception
    from sim_bridge.trailer import TrailerConfig
    from sim_bridge.trailer_sim import TrailerSimulator

    procs.start(['perception'], name='perception').wait_for('ready', 60)
    extra = [a for k, v in fallen.items() for a in ('-p', f'{k}:={v}')]
    sim = procs.start(['simulator', '--ros-args', '-p', 'backend:=trailer', '-p', 'n_boxes:=100',
                       '-p', 'seed:=3', *extra], name='sim')
    sim.wait_for('ready', 120)
    grid = _latest(ros_client, VoxelGrid, 'sim/voxel_grid', timeout=60)
    features = _latest(ros_client, Features, 'perception/features',
                       lambda m: m.state_id == grid.state_id, 60)
    config = TrailerConfig(**{('fallen_fraction_max' if k == 'fallen_fraction' else k): v
                              for k, v in fallen.items()})
    local = TrailerSimulator(n_boxes=100, seed=3, config=config)
    if fallen:
        assert local.trailer().fallen.sum() > 6     # more than a plain trailer can have
    local.reset(3)
    assert grid.state_id == local.state_id
    occupancy, resolution, origin = local.voxel_grid()
    assert (grid.size_x, grid.size_y, grid.size_z) == occupancy.shape
    assert bytes(grid.data) == occupancy.tobytes()
    expected = perception.feature_vector(
        perception.features_from_grid(occupancy, resolution, origin))
    assert np.allclose(np.asarray(features.vector), expected, atol=1e-6)
    assert features.pick_valid and features.ehcpbu > 0
    local.close()


VOLATILE_GRIDS = 'qos_overrides./sim/voxel_grid.subscription.durability:=volatile'


def test_a_volatile_grid_source_is_named_with_its_override_and_taken_with_it(procs, ros_client):
    """
    Check a volatile grid source: named with its override, and taken with it.

    DDS cannot match a sensor pipeline's volatile grids to perception's transient-local
    subscription, so the node names the override; started with it, perception takes them.
    """
    from itrs_msgs.msg import Features, VoxelGrid
    from itrs_ros.nodes.ros_common import latched_qos
    from rcl_interfaces.srv import DescribeParameters, GetParameters
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy

    strict = procs.start(['perception'], name='perception')
    strict.wait_for('ready', timeout=60)
    volatile = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                          durability=DurabilityPolicy.VOLATILE)
    pub = ros_client.node.create_publisher(VoxelGrid, 'sim/voxel_grid', volatile)
    occ = _scene()
    msg = _grid_msg(occ, state_id=7)
    ros_client.node.create_timer(0.3, lambda: pub.publish(msg))
    strict.wait_for(r'cannot match \(durability\).*-p ' + re.escape(VOLATILE_GRIDS),
                    timeout=30)

    taking = procs.start(['perception', '--ros-args', '-r', '__node:=perception_volatile',
                          '-p', 'features_topic:=perception/features_volatile',
                          '-p', VOLATILE_GRIDS], name='perception_volatile')
    taking.wait_for('ready', timeout=60)
    got = _latest(ros_client, Features, 'perception/features_volatile',
                  lambda m: m.state_id == 7, timeout=30)
    assert got.depth_rows == 8
    # the strict node, beside it all along, received none of them (a transient-local
    # subscription here would get any Features it had published)
    seen = []
    sub = ros_client.node.create_subscription(
        Features, 'perception/features', seen.append, latched_qos())
    ros_client.spin_until(lambda: False, timeout=2.0)
    ros_client.node.destroy_subscription(sub)
    pubs = [(i.node_name, i.qos_profile.durability) for i in
            ros_client.node.get_publishers_info_by_topic('/perception/features')]
    assert not [m for m in seen if m.state_id == 7], (
        procs.domain_id, [m.state_id for m in seen], pubs, strict.output())

    name = VOLATILE_GRIDS.split(':=')[0]
    value = ros_client.request(GetParameters, '/perception_volatile/get_parameters',
                               GetParameters.Request(names=[name]))
    assert [v.string_value for v in value.values] == ['volatile']
    described = ros_client.request(DescribeParameters, '/perception_volatile/describe_parameters',
                                   DescribeParameters.Request(names=[name]))
    assert described.descriptors[0].read_only
    assert strict.proc.poll() is None and taking.proc.poll() is None


def test_a_bad_qos_override_is_said_in_one_line_and_the_node_does_not_start(procs):
    bad = procs.start(['perception', '--ros-args', '-p',
                       'qos_overrides./sim/voxel_grid.subscription.durability:=sometimes'],
                      name='perception_bad')
    assert bad.wait(timeout=60) == 2
    lines = bad.stderr().strip().splitlines()
    assert len(lines) == 1 and 'qos_overrides./sim/voxel_grid' in lines[0]
    assert 'durability' in lines[0] and 'sometimes' in lines[0]
    assert 'Traceback' not in bad.output()


def test_a_reset_to_a_stored_state_says_whether_it_ends_its_episode(procs, ros_client, tmp_path):
    """A trainer resumed at the last state of a trailer starts the next one, not acts on it."""
    from itrs_ros.core.store import Store
    from itrs_ros.nodes.simulator_client import RosSimulator
    from ros_harness import spun_node
    from sim_bridge.random_table import random_oracle_table
    from sim_bridge.replay import ReplaySimulator

    table = random_oracle_table(n_episodes=2, length=4, n_actions=2, dim=5, seed=1)
    with Store(tmp_path / 'table.sqlite') as store:
        table.to_store(store)
    procs.start(['simulator', '--ros-args', '-p', 'backend:=replay',
                 '-p', f'replay_path:={tmp_path / "table.sqlite"}'],
                name='sim').wait_for('ready', 60)
    specs = ReplaySimulator(table)            # the same table names the same states
    first, last = int(table.state_ids[0]), int(table.state_ids[table.is_last()][0])
    with spun_node(ros_client, 'resuming') as node:
        sim = RosSimulator(node, [], features_topic='sim/features', timeout=30.0, retries=0)
        assert sim.load_state_spec(specs.state_spec(last), make_current=True) == last
        assert sim.done and sim.state_id == last
        assert sim.load_state_spec(specs.state_spec(first), make_current=True) == first
        assert not sim.done
        # the simulator published the state it was reset to
        np.testing.assert_allclose(sim.observe(), table.features[0], atol=1e-6)
