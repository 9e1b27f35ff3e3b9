"""
A recorded bag is training data.

Its outcomes import into a store that a trainer then trains on.
"""

import json

from itrs_ros.core.store import Store
import pytest

pytestmark = pytest.mark.ros

ARGS = ['-p', 'features_topic:=sim/features', '-p', 'actions:=[action_0, action_1, action_2]',
        '-p', 'binariser:=identity', '-p', 'max_depth:=2', '-p', 'simulate_timeout:=20.0']


from ros_harness import fresh_client, train_step as _train, wait_recorded  # noqa: E402


def _train_recorded(procs, ros_client, tmp_path, bag, recorder_params):
    """Start a simulator, a recorder and a trainer; train 8 iterations, all recorded."""
    procs.start(['simulator', '--ros-args', '-p', 'backend:=synthetic', '-p', 'seed:=6'],
                name='sim').wait_for('ready', 60)
    params = [a for p in recorder_params for a in ('-p', p)]
    recorder = procs.start(['episode_recorder', '--ros-args', '-p', f'bag_path:={bag}', *params],
                           name='recorder')
    recorder.wait_for('ready', 60)
    procs.start(['trainer', '--ros-args', '-p', f'store_path:={tmp_path / "a.sqlite"}',
                 '-p', f'policy_path:={tmp_path / "a.json"}', *ARGS],
                name='trainer_a').wait_for('ready', 60)
    first = _train(ros_client, 8)
    assert first.success, first.message
    wait_recorded(ros_client, {'/itrs/outcomes': first.dataset_size}, 60)
    return recorder, first


def test_outcomes_recorded_to_a_bag_train_a_new_trainer(procs, ros_client, tmp_path):
    from std_srvs.srv import Trigger

    bag = tmp_path / 'training_bag'
    _, first = _train_recorded(procs, ros_client, tmp_path, bag, ['topics:=[/itrs/outcomes]'])
    ros_client.spin_until(lambda: False, 1.0)
    stop = ros_client.node.create_client(Trigger, 'recorder/stop')
    counts = json.loads(ros_client.call(stop, Trigger.Request()).message)['counts']
    assert counts['/itrs/outcomes'] == first.dataset_size

    cli = procs.start(['itrs_cli', 'import-bag', str(bag), '--store', str(tmp_path / 'b.sqlite')],
                      name='import')
    assert cli.wait(60) == 0, cli.output()
    assert json.loads(cli.stdout())['imported'] == first.dataset_size
    again = procs.start(['itrs_cli', 'import-bag', str(bag), '--store',
                         str(tmp_path / 'b.sqlite')], name='import2')
    assert again.wait(60) == 0 and json.loads(again.stdout())['imported'] == 0
    with (Store(tmp_path / 'a.sqlite', readonly=True) as a,
          Store(tmp_path / 'b.sqlite', readonly=True) as b):

        def key(r):
            return (r.outcome.state_id, r.outcome.action, r.outcome.committed,
                    round(r.outcome.reward, 6))

        assert sorted(map(key, a.outcomes())) == sorted(map(key, b.outcomes()))
        ids_a, X_a, R_a = a.load_arrays()
        ids_b, X_b, R_b = b.load_arrays()
        assert list(ids_a) == list(ids_b) and (X_a == X_b).all()

    # a second trainer starts from the imported data and trains on
    procs.start(['trainer', '--ros-args', '-p', f'store_path:={tmp_path / "b.sqlite"}',
                 '-p', f'policy_path:={tmp_path / "b.json"}', *ARGS], name='trainer_b').wait_for(
        f'holds {first.dataset_size} outcomes', 60)
    procs.procs[2].stop()                          # trainer_a leaves the service to trainer_b
    with fresh_client(procs.domain_id, 'after_handover') as fresh:
        more = _train(fresh, 3)
    assert more.success, more.message
    assert more.dataset_size == (first.dataset_size + more.selection_simulations
                                 + more.transition_simulations)


def test_a_bag_whose_recorder_was_killed_is_recovered_and_is_still_training_data(
        procs, ros_client, tmp_path):
    from itrs_ros.tools.bag import offered_qos, read_messages
    from test_decision_recorder import _assert_foxglove_decodes

    bag = tmp_path / 'killed_bag'
    recorder, first = _train_recorded(
        procs, ros_client, tmp_path, bag,
        ['topics:=[/itrs/outcomes, /sim/features]', 'checkpoint_period:=0.5'])
    ros_client.spin_until(lambda: False, 1.5)          # a checkpoint after the last message
    recorder.kill()                                    # SIGKILL: the bag is never closed
    assert not (bag / 'metadata.yaml').exists()
    with pytest.raises(Exception):                     # no reader takes the bag as it is
        list(read_messages(bag))

    cli = procs.start(['itrs_cli', 'recover-bag', str(bag)], name='recover')
    assert cli.wait(60) == 0, cli.output()
    summary = json.loads(cli.stdout())
    recovered = tmp_path / 'killed_bag_recovered'
    assert summary['bag'] == str(recovered)
    assert summary['counts']['/itrs/outcomes'] == first.dataset_size
    assert summary['counts']['/sim/features'] >= 1
    by_topic = {}
    for topic, _, msg in read_messages(recovered):
        by_topic.setdefault(topic, []).append(msg)
    assert len(by_topic['/itrs/outcomes']) == first.dataset_size
    _assert_foxglove_decodes(recovered, by_topic)          # an independent reader
    # the publishers' QoS as recorded (the trainer's outcomes: reliable, transient-local)
    profile = offered_qos(recovered)['/itrs/outcomes'][0]
    assert (profile.reliability.name, profile.durability.name) == ('RELIABLE', 'TRANSIENT_LOCAL')

    cli = procs.start(['itrs_cli', 'import-bag', str(recovered), '--store',
                       str(tmp_path / 'b.sqlite')], name='import')
    assert cli.wait(60) == 0, cli.output()
    assert json.loads(cli.stdout())['imported'] == first.dataset_size
    again = procs.start(['itrs_cli', 'recover-bag', str(recovered)], name='recover_again')
    assert again.wait(60) == 2 and 'it was closed, nothing to recover' in again.stderr()


@pytest.mark.parametrize('storage', ['mcap', 'sqlite3'])
def test_a_checkpoint_puts_what_was_written_on_disk_and_nothing_after_it(tmp_path, storage):
    """The bag as a crash would leave it: a copy of its directory while it is open."""
    import shutil

    from itrs_ros.nodes.bag_writer import BagWriter
    from itrs_ros.nodes.rosbag_types import typestore
    from itrs_ros.tools.bag import read_messages
    from itrs_ros.tools.bag_recover import recover

    store = typestore()
    msg = store.types['std_msgs/msg/String']
    writer = BagWriter(tmp_path / 'bag', storage)

    def write(i):
        writer.write('/chatter', 'std_msgs/msg/String', 1000 + i,
                     store.serialize_cdr(msg(data=f'm{i}'), 'std_msgs/msg/String'))

    shutil.copytree(tmp_path / 'bag', tmp_path / 'before')
    for i in range(40):
        write(i)
    writer.checkpoint()
    for i in range(40, 47):
        write(i)                                     # after the checkpoint: in memory
    shutil.copytree(tmp_path / 'bag', tmp_path / 'crashed')
    writer.checkpoint()
    writer.close()

    summary = recover(tmp_path / 'crashed', tmp_path / 'out')
    assert summary['counts'] == {'/chatter': 40} and summary['storage'] == storage
    got = [(t, m.data) for _, t, m in read_messages(tmp_path / 'out')]
    assert got == [(1000 + i, f'm{i}') for i in range(40)]
    assert len(list(read_messages(tmp_path / 'bag'))) == 47       # the closed bag: all
    with pytest.raises(ValueError, match='nothing to recover'):
        recover(tmp_path / 'bag')
    if storage == 'mcap':
        with pytest.raises(ValueError, match='wrote nothing'):    # before any checkpoint
            recover(tmp_path / 'before')
        # a file cut inside a record (a crash mid-write): the records before it are read
        cut = tmp_path / 'cut'
        shutil.copytree(tmp_path / 'crashed', cut)
        (file,) = cut.glob('*.mcap')
        file.write_bytes(file.read_bytes()[:-5])
        assert recover(cut, tmp_path / 'cut_out')['cut']


def _outcome_bag(path, published) -> None:
    """Write a bag of /itrs/outcomes: (state, action, reward[, action_name]) each."""
    import numpy as np

    from itrs_ros.nodes.bag_writer import BagWriter
    from itrs_ros.nodes.rosbag_types import typestore

    store = typestore()
    msgtype = 'itrs_msgs/msg/Outcome'
    cls, header = store.types[msgtype], store.types['std_msgs/msg/Header']
    stamp = store.types['builtin_interfaces/msg/Time'](sec=0, nanosec=0)
    writer = BagWriter(path, 'mcap')
    for i, (state, action, reward, *name) in enumerate(published):
        msg = cls(header=header(stamp=stamp, frame_id=''), state_id=state, action=action,
                  action_name=name[0] if name else f'a{action}', committed=False,
                  reward=reward, boxes_unloaded=0, boxes_dropped=0, damage=0.0,
                  next_state_id=state, trailer_empty=False,
                  features=np.full(3, state, dtype=np.float32))
        writer.write('/itrs/outcomes', msgtype, 1000 + i, store.serialize_cdr(msg, msgtype))
    writer.close()


def test_an_outcome_recorded_twice_is_training_data_once(tmp_path):
    """A trainer restarted on its store publishes its stored outcomes again."""
    from itrs_ros.tools.bag import outcomes

    _outcome_bag(tmp_path / 'bag', [(1, 0, 0.5), (1, 1, 0.7), (1, 0, 0.5), (2, 0, 0.9)])
    got = [(o.state_id, o.action, round(o.reward, 3)) for o in outcomes(tmp_path / 'bag')]
    assert got == [(1, 0, 0.5), (1, 1, 0.7), (2, 0, 0.9)]


def test_a_bag_import_skips_what_the_store_holds_and_refuses_other_action_names(tmp_path):
    from itrs_ros.core.itrs import ITRSConfig, Trainer
    from itrs_ros.core.synthetic import SyntheticProblem
    from itrs_ros.tools.bag_import import import_bag

    first, second = tmp_path / 'first', tmp_path / 'second'
    _outcome_bag(first, [(1, 0, 0.5), (1, 1, 0.7), (2, 0, 0.9)])
    _outcome_bag(second, [(2, 0, 0.9), (3, 1, 0.2)])     # (2, 0) again: recorded twice
    store = tmp_path / 'store.sqlite'
    assert import_bag(first, store) == {'bag': str(first), 'imported': 3, 'already_held': 0}
    assert import_bag(second, store) == {'bag': str(second), 'imported': 1, 'already_held': 1}
    with Store(store, readonly=True) as st:
        assert sorted((r.outcome.state_id, r.outcome.action) for r in st.outcomes()) == \
            [(1, 0), (1, 1), (2, 0), (3, 1)]

    # another bag naming action 1 otherwise, or a bag naming one action two ways: refused
    renamed, split = tmp_path / 'renamed', tmp_path / 'split'
    _outcome_bag(renamed, [(4, 0, 0.5, 'a0'), (4, 1, 0.5, 'sweep')])
    _outcome_bag(split, [(5, 0, 0.5, 'a0'), (6, 0, 0.5, 'pick')])
    with pytest.raises(ValueError, match="1: 'sweep' in the bag, 'a1' in the store"):
        import_bag(renamed, store)
    with pytest.raises(ValueError, match="names action 0 both 'a0' and 'pick'"):
        import_bag(split, store)
    with Store(store, readonly=True) as st:
        assert st.count_outcomes() == 4                  # nothing of either was written

    # a trainer whose simulator names the actions otherwise refuses the imported data
    sim = SyntheticProblem(seed=1)                       # action_0, action_1, action_2
    with Store(store) as st, pytest.raises(ValueError, match='the imported outcomes name'):
        Trainer(sim, st, ITRSConfig(binariser='identity'))


def test_a_bag_that_cannot_grow_stops_recording_and_the_recorder_stays_up(
        procs, ros_client, tmp_path):
    """A real write failure: the recorder's file size limit (ulimit -f) is 24 KB."""
    from itrs_msgs.srv import Simulate
    from std_srvs.srv import Trigger
    from itrs_ros.tools.bag import read_messages

    procs.start(['simulator', '--ros-args', '-p', 'backend:=synthetic'],
                name='sim').wait_for('ready', 60)
    bag = tmp_path / 'full_bag'
    recorder = procs.start(
        ['bash', '-c', f'ulimit -f 24; exec episode_recorder --ros-args -p bag_path:={bag} '
                       '-p "topics:=[/sim/features]" -p checkpoint_period:=0.5'],
        name='recorder')
    recorder.wait_for('ready', 60)
    wait_recorded(ros_client, {'/sim/features': 1}, 30)

    def commits(n, state=0):
        for _ in range(n):
            answer = ros_client.request(Simulate, 'sim/simulate',
                                        Simulate.Request(state_id=state, action=0, commit=True))
            assert answer.success, answer.message
            state = answer.next_state_id
        return state

    state = commits(10)
    wait_recorded(ros_client, {'/sim/features': 11}, 30)
    ros_client.spin_until(lambda: False, 1.0)            # checkpointed: on disk
    commits(150, state)                                  # about 50 KB more: past the limit
    recorder.wait_for('recording stopped: checkpoint failed: .*File too large', 30)
    status = ros_client.request(Trigger, 'recorder/status', Trigger.Request())
    assert not status.success and 'File too large' in json.loads(status.message)['failed']
    assert recorder.proc.poll() is None                  # still up, still answering
    assert recorder.stop() == 0, recorder.output()
    assert 'Traceback' not in recorder.output()

    cli = procs.start(['itrs_cli', 'recover-bag', str(bag)], name='recover')
    assert cli.wait(60) == 0, cli.output()
    recovered = json.loads(cli.stdout())['counts']['/sim/features']
    assert 11 <= recovered < 161, recovered
    assert sum(1 for _ in read_messages(json.loads(cli.stdout())['bag'])) == recovered
