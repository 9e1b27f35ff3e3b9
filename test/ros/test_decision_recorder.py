"""
The decision node runs a trained policy, reloads it when announced, drives an episode.

The recorder writes what it saw to a bag that reads back, standard visual types included.
"""

import dataclasses
import json

import numpy as np
import pytest
from ros_harness import wait_recorded

pytestmark = pytest.mark.ros


def _policy(path, lam, seed=5, n_states=300):
    from itrs_ros.core.binarisers import IdentityBinariser
    from itrs_ros.core.policy import Policy
    from itrs_ros.core.synthetic import SyntheticProblem
    from itrs_ros.core.tree import fit

    problem = SyntheticProblem(seed=seed)
    problem.reset(1000)
    X, R = [], []
    for _ in range(n_states):
        sid = problem.state_id
        X.append(problem.observe())
        R.append([problem.reward_of(sid, a) for a in range(3)])
        problem.simulate(sid, 0, commit=True)
    X = np.asarray(X)
    binariser = IdentityBinariser().fit(X)
    tree = fit(binariser.encode(X), np.asarray(R), lam=lam, max_depth=2)
    policy = Policy(tree, binariser, problem.action_names, t=n_states, epsilon=0.35, delta=0.05)
    policy.save_atomic(path)
    return Policy.load(path)


def _wait_decision(ros_client, got, predicate, timeout=30.0):
    assert ros_client.spin_until(lambda: any(predicate(d) for d in got), timeout), \
        [(d.state_id, d.policy_id) for d in got]
    return [d for d in got if predicate(d)][-1]


def test_decisions_follow_the_policy_and_its_reload(procs, ros_client, tmp_path):
    from std_msgs.msg import String

    from itrs_msgs.msg import Decision, Features
    from itrs_msgs.srv import Simulate
    from itrs_ros.nodes.ros_common import event_qos, latched_qos

    first = _policy(tmp_path / 'policy.json', lam=0.001)
    procs.start(['simulator', '--ros-args', '-p', 'backend:=synthetic', '-p', 'seed:=5'],
                name='sim').wait_for('ready', 60)
    decision = procs.start(['decision', '--ros-args',
                            '-p', f'policy_path:={tmp_path / "policy.json"}',
                            '-p', 'features_topic:=sim/features'], name='decision')
    decision.wait_for('ready', 60)
    got, feats = [], []
    decisions = ros_client.node.create_subscription(Decision, 'decision/action', got.append,
                                                    event_qos())
    ros_client.node.create_subscription(Features, 'sim/features', feats.append, latched_qos())
    assert ros_client.spin_until(lambda: bool(feats) and decisions.get_publisher_count() > 0, 30)
    # decisions are events (volatile): act once so that a new state is decided while we listen
    simulate = ros_client.node.create_client(Simulate, 'sim/simulate')
    moved = ros_client.call(simulate, Simulate.Request(state_id=feats[-1].state_id, action=0,
                                                       commit=True))
    assert ros_client.spin_until(lambda: feats[-1].state_id == moved.next_state_id, 30)
    x = np.asarray(feats[-1].vector)
    d = _wait_decision(ros_client, got, lambda m: m.state_id == moved.next_state_id)
    expected = first.decide(x)
    assert (d.action, d.leaf, d.policy_id) == (expected.action, expected.leaf, first.policy_id)
    assert d.expected_reward == pytest.approx(expected.expected_reward)
    assert list(d.leaf_counts) == [int(c) for c in expected.counts]
    assert d.action_name == f'action_{d.action}'

    # A second policy (one leaf: a heavy leaf penalty) announced on itrs/policy_updated.
    second = _policy(tmp_path / 'policy2.json', lam=1.0)
    assert second.tree.n_leaves == 1 and second.policy_id != first.policy_id
    announce = ros_client.node.create_publisher(String, 'itrs/policy_updated', latched_qos())
    announce.publish(String(data=str(tmp_path / 'policy2.json')))
    decision.wait_for(f'policy {second.policy_id} loaded', 30)
    moved = ros_client.call(simulate, Simulate.Request(state_id=feats[-1].state_id, action=0,
                                                       commit=True))
    d2 = _wait_decision(ros_client, got, lambda m: m.state_id == moved.next_state_id)
    assert d2.policy_id == second.policy_id and d2.leaf == 0

    # A file that is no policy: said in one line; the node keeps deciding with the last.
    (tmp_path / 'bad.json').write_text('[1, 2]')
    announce.publish(String(data=str(tmp_path / 'bad.json')))
    decision.wait_for(r'cannot load policy .*bad\.json: .*holds a JSON list', 30)
    moved = ros_client.call(simulate, Simulate.Request(state_id=feats[-1].state_id, action=0,
                                                       commit=True))
    d3 = _wait_decision(ros_client, got, lambda m: m.state_id == moved.next_state_id)
    assert d3.policy_id == second.policy_id

    # /diagnostics says so: the policy it decides with, the file it did not take, and
    # what it has decided (a status once a second)
    from diagnostic_msgs.msg import DiagnosticStatus
    from ros_harness import status_values, statuses
    health = statuses(ros_client, 'decision: policy')
    assert ros_client.spin_until(lambda: bool(health), 10)
    status = health[-1]
    values = status_values(status)
    assert status.level == DiagnosticStatus.WARN, status
    assert status.message.startswith(f'deciding with policy {second.policy_id}; the newest '
                                     'file was not taken: cannot load policy'), status.message
    assert values['policy_id'] == second.policy_id and values['leaves'] == '1'
    assert values['last_state_id'] == str(d3.state_id)
    assert int(values['decisions']) >= 3 and float(values['latency_ms_median']) > 0
    # a good file again clears the warning
    announce.publish(String(data=str(tmp_path / 'policy.json')))
    decision.wait_for(f'policy {first.policy_id} loaded', 30)
    assert ros_client.spin_until(
        lambda: health[-1].message == f'deciding with policy {first.policy_id}', 10), \
        health[-1].message
    assert health[-1].level == DiagnosticStatus.OK
    assert decision.proc.poll() is None and 'Traceback' not in decision.output()


def test_episode_is_driven_and_recorded_to_a_bag(procs, ros_client, tmp_path):
    from std_srvs.srv import Trigger

    from itrs_ros.tools.bag import offered_qos, read_messages
    from rosbags.interfaces import QosDurability, QosReliability

    _policy(tmp_path / 'policy.json', lam=0.001)
    bag = tmp_path / 'episode_bag'
    procs.start(['simulator', '--ros-args', '-p', 'backend:=synthetic', '-p', 'seed:=5'],
                name='sim').wait_for('ready', 60)
    recorder = procs.start(['episode_recorder', '--ros-args', '-p', f'bag_path:={bag}',
                            '-p', 'storage:=mcap',
                            '-p', 'topics:=[/sim/features, /decision/action]'], name='recorder')
    recorder.wait_for('recording', 60)
    # the episode starts once the recorder holds the first state (as the main job does):
    # discovery between two processes can take a few seconds on a loaded machine
    recorder.wait_for('first message on /sim/features', 60)
    procs.start(['decision', '--ros-args', '-p', f'policy_path:={tmp_path / "policy.json"}',
                 '-p', 'features_topic:=sim/features', '-p', 'max_episode_steps:=6'],
                name='decision').wait_for('ready', 60)
    run = ros_client.node.create_client(Trigger, 'decision/run_episode')
    answer = ros_client.call(run, Trigger.Request(), timeout=60)
    assert answer.success, answer.message
    summary = json.loads(answer.message)
    assert summary['steps'] == 6 and sum(summary['actions'].values()) == 6
    # every decision of the episode reaches the recorder before it closes the bag; the
    # recorder may discover the decision node seconds after the episode (its transient-
    # local history then brings every decision at once)
    wait_recorded(ros_client, {'/sim/features': 7, '/decision/action': 6}, 60)
    assert ros_client.spin_until(lambda: False, 1.0) is False
    stop = ros_client.node.create_client(Trigger, 'recorder/stop')
    closed = ros_client.call(stop, Trigger.Request())
    assert closed.success
    counts = json.loads(closed.message)['counts']
    assert counts['/sim/features'] == 7          # the first state and one per committed step
    assert counts['/decision/action'] >= 6
    assert (bag / 'metadata.yaml').is_file()
    messages = list(read_messages(bag))
    topics = {t for t, _, _ in messages}
    assert topics == {'/sim/features', '/decision/action'}
    feature_ids = [m.state_id for t, _, m in messages if t == '/sim/features']
    decided = {m.state_id for t, _, m in messages if t == '/decision/action'}
    assert len(set(feature_ids)) == 7
    assert set(feature_ids[:-1]) <= decided      # a decision for every state acted on
    assert all(len(m.vector) == 50 for t, _, m in messages if t == '/sim/features')
    # what each topic's one publisher offered, kept for `ros2 bag play` to offer again
    qos = offered_qos(bag)
    assert sorted(qos) == ['/decision/action', '/sim/features']
    for profiles in qos.values():
        assert [(q.reliability, q.durability) for q in profiles] == [
            (QosReliability.RELIABLE, QosDurability.TRANSIENT_LOCAL)]


def test_an_episode_refuses_a_policy_of_another_action_set_before_any_commit(
        procs, ros_client, tmp_path):
    from std_msgs.msg import String
    from std_srvs.srv import Trigger

    from itrs_msgs.msg import Features
    from itrs_ros.core.policy import Policy
    from itrs_ros.nodes.ros_common import latched_qos

    right = _policy(tmp_path / 'policy.json', lam=0.001)
    # the same tree over the actions in another order: its action k is another action
    names = tuple(reversed(right.action_names))
    wrong = Policy(right.tree, right.binariser, names, t=right.t, epsilon=0.35, delta=0.05)
    wrong.save_atomic(tmp_path / 'wrong.json')
    procs.start(['simulator', '--ros-args', '-p', 'backend:=synthetic', '-p', 'seed:=5'],
                name='sim').wait_for('ready', 60)
    decision = procs.start(['decision', '--ros-args',
                            '-p', f'policy_path:={tmp_path / "wrong.json"}',
                            '-p', 'features_topic:=sim/features', '-p', 'max_episode_steps:=1'],
                           name='decision')
    decision.wait_for('ready', 60)
    feats = []
    ros_client.node.create_subscription(Features, 'sim/features', feats.append, latched_qos())
    assert ros_client.spin_until(lambda: bool(feats), 30)
    start = feats[-1].state_id

    def episode():
        return ros_client.request(Trigger, 'decision/run_episode', Trigger.Request(), timeout=60)

    def refused(start):
        answer = episode()
        assert not answer.success and 'no action committed' in answer.message, answer.message
        said = f'decides between {list(names)}, the simulator serves {list(right.action_names)}'
        assert said in answer.message
        ros_client.spin_until(lambda: False, 0.5)
        assert feats[-1].state_id == start           # the simulator did not move

    announce = ros_client.node.create_publisher(String, 'itrs/policy_updated', latched_qos())
    refused(start)                                   # the node's first episode
    announce.publish(String(data=str(tmp_path / 'policy.json')))
    decision.wait_for(f'policy {right.policy_id} loaded', 30)
    answer = episode()
    assert answer.success and json.loads(answer.message)['steps'] == 1, answer.message
    assert ros_client.spin_until(lambda: feats[-1].state_id != start, 30)
    announce.publish(String(data=str(tmp_path / 'wrong.json')))
    decision.wait_for(f'policy {wrong.policy_id} loaded', 30, times=2)
    refused(feats[-1].state_id)                      # after a good policy's episode
    assert decision.proc.poll() is None and 'Traceback' not in decision.output()


def test_a_simulator_served_twice_refuses_episodes_until_one_server_is_left(
        procs, ros_client, tmp_path):
    from std_srvs.srv import Trigger

    _policy(tmp_path / 'policy.json', lam=0.001)
    sims = [procs.start(['simulator', '--ros-args', '-p', 'backend:=synthetic', '-p', 'seed:=5'],
                        name=name) for name in ('sim_a', 'sim_b')]    # one name and namespace
    for sim in sims:
        sim.wait_for('ready', 60)
    decision = procs.start(['decision', '--ros-args',
                            '-p', f'policy_path:={tmp_path / "policy.json"}',
                            '-p', 'features_topic:=sim/features', '-p', 'max_episode_steps:=1',
                            '-p', 'duplicate_grace:=1.0'], name='decision')
    decision.wait_for(r'\[ERROR\].*2 nodes serve /sim/simulate', 30)

    def episode():
        return ros_client.request(Trigger, 'decision/run_episode', Trigger.Request(), timeout=60)

    answer = episode()
    assert not answer.success and '2 nodes serve /sim/simulate' in answer.message
    assert 'stop all but one' in answer.message
    assert sims[1].stop() == 0
    decision.wait_for('/sim/simulate has one server again: episodes are accepted', 30)
    answer = episode()
    assert answer.success and json.loads(answer.message)['steps'] == 1, answer.message


def test_episode_starts_from_the_simulators_current_state(procs, ros_client, tmp_path):
    """After a Reset, the episode unloads the new trailer, not an older latched state."""
    from std_srvs.srv import Trigger

    from itrs_msgs.msg import Decision
    from itrs_msgs.srv import Reset, Simulate
    from itrs_ros.nodes.ros_common import event_qos

    _policy(tmp_path / 'policy.json', lam=0.001)
    procs.start(['simulator', '--ros-args', '-p', 'backend:=synthetic', '-p', 'seed:=5'],
                name='sim').wait_for('ready', 60)
    # History before the decision node exists: three committed states in the latched topic.
    sim = ros_client.node.create_client(Simulate, 'sim/simulate')
    reset = ros_client.node.create_client(Reset, 'sim/reset')
    state = ros_client.call(reset, Reset.Request(seed=1)).state_id
    for _ in range(2):
        answer = ros_client.call(sim, Simulate.Request(state_id=state, action=0, commit=True))
        state = answer.next_state_id
    procs.start(['decision', '--ros-args', '-p', f'policy_path:={tmp_path / "policy.json"}',
                 '-p', 'features_topic:=sim/features', '-p', 'max_episode_steps:=2'],
                name='decision').wait_for('ready', 60)
    seen = []
    ros_client.node.create_subscription(Decision, 'decision/action',
                                        lambda m: seen.append(m.state_id),
                                        event_qos())
    fresh = ros_client.call(reset, Reset.Request(seed=2))
    assert fresh.success
    assert ros_client.spin_until(lambda: fresh.state_id in seen, 30)
    answer = ros_client.call(ros_client.node.create_client(Trigger, 'decision/run_episode'),
                             Trigger.Request(),
                             timeout=60)
    assert answer.success, answer.message
    summary = json.loads(answer.message)
    assert summary['start_state_id'] == fresh.state_id and summary['steps'] == 2


def test_recorder_writes_sqlite3_bags_too(procs, ros_client, tmp_path):
    from std_srvs.srv import Trigger

    from itrs_ros.tools.bag import read_messages

    bag = tmp_path / 'sq_bag'
    procs.start(['simulator', '--ros-args', '-p', 'backend:=synthetic'],
                name='sim').wait_for('ready', 60)
    rec = procs.start(['episode_recorder', '--ros-args', '-p', f'bag_path:={bag}',
                       '-p', 'storage:=sqlite3',
                       '-p', 'topics:=[/sim/features]'], name='recorder')
    rec.wait_for('recording', 60)
    rec.wait_for('first message on /sim/features', 60)
    stop = ros_client.node.create_client(Trigger, 'recorder/stop')
    assert ros_client.call(stop, Trigger.Request()).success
    assert list(bag.glob('*.db3'))
    assert [t for t, _, _ in read_messages(bag)] == ['/sim/features']
    # status after the stop: the bag is closed and holds what its counts say
    status = ros_client.call(ros_client.node.create_client(Trigger, 'recorder/status'),
                             Trigger.Request())
    report = json.loads(status.message)
    assert status.success and report['closed'] and report['counts'] == {'/sim/features': 1}


def _trailer_policy(path, seed=0):
    """Fit a policy over the trailer's 65 features and its actions [pick, sweep]."""
    from itrs_ros.core.binarisers import ThermometerBinariser
    from itrs_ros.core.policy import Policy
    from itrs_ros.core.tree import fit

    rng = np.random.default_rng(seed)
    X = rng.random((200, 65)).astype(np.float32)
    R = np.stack([X[:, 0], 1.0 - X[:, 0]], axis=1)        # pick where the top-left is far
    binariser = ThermometerBinariser(levels=2).fit(X)
    tree = fit(binariser.encode(X), R, lam=0.001, max_depth=1)
    policy = Policy(tree, binariser, ('pick', 'sweep'), t=200, epsilon=0.35, delta=0.05)
    policy.save_atomic(path)
    return policy


def trailer_decision_graph(procs, tmp_path, boxes=120):
    """Start perception, a PyBullet trailer and a decision node on a fitted policy."""
    _trailer_policy(tmp_path / 'policy.json')
    procs.start(['perception'], name='perception').wait_for('ready', 60)
    procs.start(['simulator', '--ros-args', '-p', 'backend:=trailer', '-p', f'n_boxes:={boxes}'],
                name='sim').wait_for('ready', 120)
    decision = procs.start(['decision', '--ros-args',
                            '-p', f'policy_path:={tmp_path / "policy.json"}',
                            '-p', 'max_episode_steps:=200'], name='decision')
    decision.wait_for('ready', 60)
    return decision


def _plain(value):
    """Return a decoded message as nested lists and dicts, whichever library decoded it."""
    if isinstance(value, (bytes, bytearray, memoryview)):
        return list(bytes(value))
    if isinstance(value, np.ndarray):
        if value.dtype.kind == 'f':                        # NaN compares unequal to itself
            return [_plain(v) for v in value.tolist()]
        return value.tolist()
    if isinstance(value, (list, tuple)):
        return [_plain(v) for v in value]
    if isinstance(value, float) and value != value:
        return 'nan'
    if dataclasses.is_dataclass(value):                   # rosbags
        names = [f.name for f in dataclasses.fields(value)]
    else:
        names = getattr(value, '__slots__', None)         # mcap_ros2's classes
        if names is None:
            return value
    # ROS 2 field names are lower case, constants upper case: keep the fields
    return {n: _plain(getattr(value, n)) for n in names
            if not n.startswith('__') and not n.isupper()}


def _assert_foxglove_decodes(bag, by_topic):
    """
    Open the bag's MCAP file with Foxglove's own reader and ROS 2 decoder.

    They know no itrs_msgs type: each message is decoded from the schema the bag carries,
    as Foxglove does, and must equal what rosbags read with the package's definitions.
    """
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    from itrs_ros.nodes.bag_writer import TOPICS

    [path] = bag.glob('*.mcap')
    decoded: dict = {}
    with open(path, 'rb') as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        assert reader.get_header().profile == 'ros2'
        for schema, channel, _, msg in reader.iter_decoded_messages(log_time_order=True):
            assert (schema.encoding, channel.message_encoding) == ('ros2msg', 'cdr')
            assert schema.name == TOPICS[channel.topic]
            decoded.setdefault(channel.topic, []).append(_plain(msg))
    expected = {t: [_plain(m) for m in ms] for t, ms in by_topic.items() if ms}
    assert decoded == expected


VISUAL_TOPICS = ['/sim/voxel_grid', '/perception/features', '/decision/action',
                 '/sim/occupied_voxels', '/sim/boxes', '/perception/depth_image',
                 '/perception/ehcpbu_prism', '/decision/markers']


def test_trailer_episode_bag_carries_standard_visual_types(procs, ros_client, tmp_path):
    """
    Unload the PyBullet trailer for a few steps, recorded, and decode the bag.

    The bag's PointCloud2, Image and markers are checked against the grids and
    features recorded beside them, and the episode is rendered from the bag alone.
    """
    from std_srvs.srv import Trigger

    from itrs_ros.core import perception
    from itrs_ros.core.grid_check import grid_array
    from itrs_ros.nodes.visual_geometry import occupied_points
    from itrs_ros.tools.bag import read_messages

    _trailer_policy(tmp_path / 'policy.json')
    bag = tmp_path / 'visual_bag'
    recorder = procs.start(['episode_recorder', '--ros-args', '-p', f'bag_path:={bag}',
                            '-p', f'topics:=[{", ".join(VISUAL_TOPICS)}]'], name='recorder')
    recorder.wait_for('recording', 60)
    procs.start(['perception'], name='perception').wait_for('ready', 60)
    procs.start(['decision', '--ros-args', '-p', f'policy_path:={tmp_path / "policy.json"}',
                 '-p', 'max_episode_steps:=3'], name='decision').wait_for('ready', 60)
    procs.start(['simulator', '--ros-args', '-p', 'backend:=trailer', '-p', 'n_boxes:=40',
                 '-p', 'seed:=4'],
                name='sim').wait_for('ready', 120)
    # State topics keep only their last few messages for a late-matched subscriber.
    wait_recorded(ros_client, ['/sim/voxel_grid', '/sim/occupied_voxels',
                               '/perception/features', '/decision/markers'], 60)
    run = ros_client.node.create_client(Trigger, 'decision/run_episode')
    answer = ros_client.call(run, Trigger.Request(), timeout=200)
    assert answer.success, answer.message
    steps = json.loads(answer.message)['steps']
    assert steps >= 1
    ros_client.spin_until(lambda: False, 1.5)     # the last state's messages reach the recorder
    closed = ros_client.call(ros_client.node.create_client(Trigger, 'recorder/stop'),
                             Trigger.Request())
    assert closed.success

    by_topic: dict = {t: [] for t in VISUAL_TOPICS}
    for topic, _, msg in read_messages(bag):
        by_topic[topic].append(msg)
    counts = json.loads(closed.message)['counts']
    assert counts == {t: len(m) for t, m in by_topic.items() if m}, closed.message
    _assert_foxglove_decodes(bag, by_topic)
    grids = {(g.header.stamp.sec, g.header.stamp.nanosec): g for g in by_topic['/sim/voxel_grid']}
    features = {f.state_id: f for f in by_topic['/perception/features']}
    assert len(grids) >= steps + 1 and len(by_topic['/sim/occupied_voxels']) >= steps + 1, \
        closed.message

    for cloud in by_topic['/sim/occupied_voxels']:
        grid = grids[(cloud.header.stamp.sec, cloud.header.stamp.nanosec)]   # same header
        occ = grid_array(grid.encoding, (grid.size_x, grid.size_y, grid.size_z), grid.data)
        assert cloud.header.frame_id == grid.header.frame_id == 'trailer'
        assert cloud.width * cloud.height == int((occ == perception.OCCUPIED).sum()) > 0
        assert [f.name for f in cloud.fields] == ['x', 'y', 'z'] and cloud.point_step == 12
        points = np.frombuffer(bytes(cloud.data), dtype=np.float32).reshape(-1, 3)
        origin = (grid.origin.x, grid.origin.y, grid.origin.z)
        # the grid's resolution travels as float32: equal to a micrometre
        assert np.allclose(points, occupied_points(occ, grid.resolution, origin), atol=1e-6)

    # the boxes: the first state's are the seeded trailer's, and the trailer empties
    from sim_bridge.trailer_sim import TrailerSimulator
    local = TrailerSimulator(n_boxes=40, seed=4)
    local.reset(4)
    record = local.record()
    local.close()
    box_arrays = by_topic['/sim/boxes']
    assert len(box_arrays) >= steps + 1
    first = box_arrays[0].markers[1:]
    assert [m.id for m in first] == [int(i) for i in record.ids]
    assert np.allclose([[m.pose.position.x, m.pose.position.y, m.pose.position.z] for m in first],
                       record.positions, atol=1e-9)
    assert len(box_arrays[-1].markers) <= len(box_arrays[0].markers)

    images = by_topic['/perception/depth_image']
    assert len(images) >= steps + 1
    stamps = {(f.header.stamp.sec, f.header.stamp.nanosec): f for f in features.values()}
    for image in images:
        feat = stamps[(image.header.stamp.sec, image.header.stamp.nanosec)]
        assert (image.height, image.width, image.encoding) == (8, 8, '32FC1')
        assert image.step == 32
        pixels = np.frombuffer(bytes(image.data), dtype=np.float32).reshape(8, 8)
        assert np.array_equal(pixels, np.asarray(feat.depth, dtype=np.float32).reshape(8, 8))
        assert np.array_equal(pixels.reshape(-1), np.asarray(feat.vector[:64], dtype=np.float32))

    for prism in by_topic['/perception/ehcpbu_prism']:
        feat = stamps[(prism.header.stamp.sec, prism.header.stamp.nanosec)]
        assert prism.type == 1                                    # CUBE
        assert prism.pose.position.x == pytest.approx(feat.pick_point.x, abs=1e-6)
        assert prism.pose.position.y == pytest.approx(
            feat.pick_point.y + perception.GRAB_DEPTH / 2, abs=1e-6)
        assert (prism.scale.x, prism.scale.y, prism.scale.z) == pytest.approx(
            (perception.PLUNGER_WIDTH, perception.GRAB_DEPTH, perception.PLUNGER_HEIGHT))

    decisions = {d.state_id: d for d in by_topic['/decision/action']}
    assert by_topic['/decision/markers']
    for array in by_topic['/decision/markers']:
        first, *shapes = array.markers
        assert first.action == 3                                   # DELETEALL: the state before
        text = [m for m in shapes if m.type == 9]                  # TEXT_VIEW_FACING
        assert len(text) == 1
        name, leaf = text[0].text.split(' (leaf ')
        matching = [d for d in decisions.values() if (d.header.stamp.sec, d.header.stamp.nanosec)
                    == (array.markers[0].header.stamp.sec, array.markers[0].header.stamp.nanosec)]
        assert matching and matching[0].action_name == name and leaf == f'{matching[0].leaf})'
        cubes = [m for m in shapes if m.type == 1]
        assert len(cubes) == 1
        if name == 'sweep':                                        # the floor strip, 1 m reach
            assert cubes[0].scale.y == pytest.approx(1.0) and cubes[0].pose.position.z < 0.05
        else:                                                      # the plunger's face
            assert cubes[0].scale.x == pytest.approx(perception.PLUNGER_WIDTH)

    # the episode rendered from the bag alone (PyBullet's CPU renderer)
    from itrs_ros.tools.render import render_episode
    rendered = render_episode(bag, tmp_path / 'pictures', frames=3, size=(160, 120))
    assert rendered['states'] == len(box_arrays) and rendered['frames'] == min(3, len(box_arrays))
    assert (tmp_path / 'pictures' / 'episode.gif').is_file()
    assert (tmp_path / 'pictures' / 'frame_000.png').is_file()


def test_an_action_that_unloads_nothing_is_not_repeated(procs, ros_client, tmp_path):
    """
    A policy that always sweeps, on a trailer whose floor the first sweep clears.

    Sweeping a clear floor changes nothing, so a deterministic policy would sweep to
    the step limit; the episode commits the leaf's other action instead, and sweeps
    again once a box has been unloaded.
    """
    from std_srvs.srv import Trigger

    from itrs_ros.core.binarisers import ThermometerBinariser
    from itrs_ros.core.policy import Policy
    from itrs_ros.core.tree import fit

    X = np.random.default_rng(0).random((50, 65)).astype(np.float32)
    R = np.tile([0.5, 0.7], (50, 1))                     # sweep everywhere
    binariser = ThermometerBinariser(levels=2).fit(X)
    tree = fit(binariser.encode(X), R, lam=0.01, max_depth=0)
    Policy(tree, binariser, ('pick', 'sweep'), t=50, epsilon=0.35,
           delta=0.05).save_atomic(tmp_path / 'policy.json')
    procs.start(['perception'], name='perception').wait_for('ready', 60)
    decision = procs.start(['decision', '--ros-args',
                            '-p', f'policy_path:={tmp_path / "policy.json"}',
                            '-p', 'max_episode_steps:=6',
                            '-p', 'avoid_idle_repeats:=true'], name='decision')
    decision.wait_for('ready', 60)
    procs.start(['simulator', '--ros-args', '-p', 'backend:=trailer', '-p', 'n_boxes:=40',
                 '-p', 'seed:=4'], name='sim').wait_for('ready', 120)
    run = ros_client.node.create_client(Trigger, 'decision/run_episode')
    answer = ros_client.call(run, Trigger.Request(), timeout=200)
    assert answer.success, answer.message
    summary = json.loads(answer.message)
    assert summary['steps'] == 6 and not summary['stalled']
    assert summary['actions'].get('pick', 0) >= 2 and summary['idle_overrides'] >= 2
    assert summary['actions']['pick'] == summary['idle_overrides']
    decision.wait_for('unloaded nothing, committing pick instead', 10)


def test_an_episode_where_no_action_unloads_a_box_ends(procs, ros_client, tmp_path):
    # The synthetic problem has no boxes: with the guard on, each of its three actions
    # unloads nothing once, and the episode stops there instead of at the step limit.
    from std_srvs.srv import Trigger

    _policy(tmp_path / 'policy.json', lam=0.001)
    procs.start(['simulator', '--ros-args', '-p', 'backend:=synthetic', '-p', 'seed:=5'],
                name='sim').wait_for('ready', 60)
    decision = procs.start(['decision', '--ros-args',
                            '-p', f'policy_path:={tmp_path / "policy.json"}',
                            '-p', 'features_topic:=sim/features', '-p', 'max_episode_steps:=10',
                            '-p', 'avoid_idle_repeats:=true'], name='decision')
    decision.wait_for('ready', 60)
    run = ros_client.node.create_client(Trigger, 'decision/run_episode')
    answer = ros_client.call(run, Trigger.Request(), timeout=60)
    assert answer.success, answer.message
    summary = json.loads(answer.message)
    assert summary['stalled'] and summary['steps'] == 3
    assert sorted(summary['actions'].values()) == [1, 1, 1]
    decision.wait_for('no action unloaded a box', 10)
