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


def test_outcomes_recorded_to_a_bag_train_a_new_trainer(procs, ros_client, tmp_path):
    from std_srvs.srv import Trigger

    procs.start(['simulator', '--ros-args', '-p', 'backend:=synthetic', '-p', 'seed:=6'],
                name='sim').wait_for('ready', 60)
    bag = tmp_path / 'training_bag'
    procs.start(['episode_recorder', '--ros-args', '-p', f'bag_path:={bag}', '-p',
                 'topics:=[/itrs/outcomes]'],
                name='recorder').wait_for('ready', 60)
    procs.start(['trainer', '--ros-args', '-p', f'store_path:={tmp_path / "a.sqlite"}',
                 '-p', f'policy_path:={tmp_path / "a.json"}', *ARGS],
                name='trainer_a').wait_for('ready', 60)
    first = _train(ros_client, 8)
    assert first.success, first.message
    wait_recorded(ros_client, {'/itrs/outcomes': first.dataset_size}, 60)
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
