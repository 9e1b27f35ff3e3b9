"""A pool of simulator nodes serving one trainer (issue: scale-out)."""

import json
import signal

from itrs_ros.core.store import Store
import numpy as np
import pytest

pytestmark = pytest.mark.ros

# sample_rule 'kept': every kept action of a state is tried, so a step has several trials
# to spread over the pool (the default, 'plausible_leaf', runs a single trial per state).
ARGS = ['-p', 'features_topic:=sim/features', '-p', 'actions:=[action_0, action_1, action_2]',
        '-p', 'binariser:=identity', '-p', 'max_depth:=2', '-p', 'epsilon:=0.45',
        '-p', 'delta:=0.45', '-p', 'seed:=3', '-p', 'sample_rule:=kept']


def _sims(procs, namespaces, seed=2):
    out = {}
    for ns in namespaces:
        remap = ['-r', f'__ns:={ns}'] if ns else []
        proc = procs.start(['simulator', '--ros-args', '-p', 'backend:=synthetic', '-p',
                            f'seed:={seed}', *remap],
                           name=f'sim{ns.replace("/", "_") or "_root"}')
        proc.wait_for('ready', 60)
        out[ns] = proc
    return out


def _trainer(procs, tmp_path, name, pool, timeout=20.0):
    extra = ['-p', f'simulators:=[{", ".join(pool)}]'] if pool else []
    proc = procs.start(['trainer', '--ros-args', '-p',
                        f'store_path:={tmp_path / (name + ".sqlite")}',
                        '-p', f'policy_path:={tmp_path / (name + ".json")}', '-p',
                        f'simulate_timeout:={timeout}',
                        *ARGS, *extra], name=name)
    proc.wait_for('ready', 60)
    for ns in pool:                       # the trainer has discovered every simulator
        proc.wait_for(f'simulator {ns} is up', 60)
    return proc


from ros_harness import fresh_client, train_step as _train  # noqa: E402


def _dataset(path):
    with Store(path, readonly=True) as store:
        ids, X, R = store.load_arrays()
        return ids, X, R, store.outcomes()


def test_two_simulators_share_the_work_and_give_the_single_simulator_dataset(
        procs, ros_client, tmp_path):
    _sims(procs, ['', '/sim_1'])
    pooled = _trainer(procs, tmp_path, 'pooled', ['/sim_1'])
    answer = _train(ros_client, 30)
    assert answer.success, answer.message
    served = json.loads(answer.message)['simulators']
    assert served['/']['served'] > 0 and served['/sim_1']['served'] > 0, served
    # every trial, wherever it ran, plus every commit (on the primary)
    assert (sum(v['served'] for v in served.values())
            == answer.selection_simulations + answer.iterations_done)
    pooled.stop()

    # the same seeds on one simulator, from a fresh start of the stream
    with fresh_client(procs.domain_id, 'single_run') as fresh:
        _trainer(procs, tmp_path, 'single', [])
        single = _train(fresh, 30)
    assert single.success, single.message
    ids_p, X_p, R_p, _ = _dataset(tmp_path / 'pooled.sqlite')
    ids_s, X_s, R_s, _ = _dataset(tmp_path / 'single.sqlite')
    assert list(ids_p) == list(ids_s)
    assert np.array_equal(X_p, X_s)
    assert np.array_equal(
        np.isnan(R_p), np.isnan(R_s)) and np.allclose(np.nan_to_num(R_p), np.nan_to_num(R_s))


def test_a_simulator_killed_mid_step_leaves_the_step_to_the_other(procs, ros_client, tmp_path):
    from itrs_msgs.msg import Outcome
    from itrs_msgs.srv import TrainStep
    from itrs_ros.nodes.ros_common import event_qos

    sims = _sims(procs, ['', '/sim_1'])
    trainer = _trainer(procs, tmp_path, 'pooled', ['/sim_1'], timeout=2.0)
    seen = []
    ros_client.node.create_subscription(Outcome, 'itrs/outcomes', seen.append, event_qos())
    client = ros_client.node.create_client(TrainStep, 'itrs/train_step')
    ros_client.wait_for_service(client)
    future = client.call_async(TrainStep.Request(iterations=150))
    assert ros_client.spin_until(lambda: len(seen) >= 30, 120), len(seen)
    sims['/sim_1'].send_signal(signal.SIGKILL)
    assert ros_client.spin_until(future.done, 240), trainer.output()[-2000:]
    answer = future.result()
    assert answer.success, answer.message
    assert answer.iterations_done == 150
    served = json.loads(answer.message)['simulators']
    assert served['/sim_1']['served'] > 0 and served['/sim_1']['failures'] >= 1, served
    _, _, _, rows = _dataset(tmp_path / 'pooled.sqlite')
    trials = [(r.outcome.state_id, r.outcome.action) for r in rows if r.kind == 'selection']
    assert len(trials) == len(set(trials))              # every outcome stored once
    assert len(rows) == answer.selection_simulations + answer.transition_simulations
    assert trainer.proc.poll() is None


def test_trainer_discovers_the_simulators_serving_the_contract(procs, ros_client, tmp_path):
    _sims(procs, ['', '/sim_a', '/sim_b'])
    proc = procs.start(['trainer', '--ros-args', '-p', f'store_path:={tmp_path / "d.sqlite"}',
                        '-p', f'policy_path:={tmp_path / "d.json"}', '-p',
                        'discover_simulators:=true', *ARGS],
                       name='trainer')
    proc.wait_for('ready', 60)
    for ns in ('/sim_a', '/sim_b'):
        proc.wait_for(f'simulator {ns} is up', 60)
    answer = _train(ros_client, 20)
    assert answer.success, answer.message
    served = json.loads(answer.message)['simulators']
    assert set(served) == {'/', '/sim_a', '/sim_b'}, served
    assert sum(v['served'] > 0 for v in served.values()) >= 2


@pytest.mark.timeout(400)
def test_pybullet_pool_adopts_outcomes_and_matches_a_single_simulator(procs, ros_client, tmp_path):
    """
    Spread trailer trials over two simulators, the primary adopting the other's outcomes.

    The dataset is bit-identical to one simulator's on the same seeds.
    """
    from ros_harness import fresh_client
    from std_srvs.srv import Trigger

    trailer = ['-p', 'backend:=trailer', '-p', 'n_boxes:=40', '-p', 'seed:=5']
    args = ['-p', 'features_topic:=perception/features', '-p', 'actions:=[pick, sweep]', '-p',
            'method:=naive',
            '-p', 'binariser:=thermometer', '-p', 'max_depth:=2', '-p', 'seed:=5', '-p',
            'simulate_timeout:=120.0']

    def run(name, pool):
        sims = [procs.start(['simulator', '--ros-args', *trailer, '-r', f'__ns:={ns}'] if ns else
                            ['simulator', '--ros-args', *trailer],
                            name=f'{name}_sim{ns.replace("/", "_")}')
                for ns in ['', *pool]]
        per = procs.start(['perception'], name=f'{name}_perception')
        for p in (*sims, per):
            p.wait_for('ready', 120)
        extra = ['-p', f'simulators:=[{", ".join(pool)}]'] if pool else []
        tr = procs.start(['trainer', '--ros-args', '-p',
                          f'store_path:={tmp_path / (name + ".sqlite")}',
                          '-p', f'policy_path:={tmp_path / (name + ".json")}', *args, *extra],
                         name=f'{name}_trainer')
        tr.wait_for('ready', 60)
        for ns in pool:
            tr.wait_for(f'simulator {ns} is up', 60)
        with fresh_client(procs.domain_id, f'{name}_client') as client:
            answer = _train(client, 6, timeout=300)
            # each simulator's own count of the actions it ran in PyBullet
            counted = {ns: json.loads(client.request(Trigger, f'{ns}/sim/describe',
                                                     Trigger.Request()).message)['physics_runs']
                       for ns in ['', *pool]}
        for p in (tr, per, *sims):
            p.stop()
        return answer, counted

    pooled, counted_p = run('pooled', ['/sim_1'])
    assert pooled.success, pooled.message
    served = json.loads(pooled.message)['simulators']
    assert served['/sim_1']['served'] > 0
    single, counted_s = run('single', [])
    assert single.success, single.message
    # a physics run happens once in the pool: adopted outcomes are not run again
    runs = json.loads(pooled.message)['physics_runs']
    assert runs == json.loads(single.message)['physics_runs'] == counted_s[''], counted_s
    assert sum(counted_p.values()) == runs and counted_p['/sim_1'] > 0, counted_p
    ids_p, X_p, R_p, rows_p = _dataset(tmp_path / 'pooled.sqlite')
    ids_s, X_s, R_s, rows_s = _dataset(tmp_path / 'single.sqlite')
    assert list(ids_p) == list(ids_s) and np.array_equal(X_p, X_s)
    assert np.array_equal(R_p, R_s, equal_nan=True)

    def key(r):
        return (r.outcome.state_id, r.outcome.action, r.outcome.boxes_unloaded,
                r.outcome.next_state_id)

    assert sorted(map(key, rows_p)) == sorted(map(key, rows_s))


def test_a_simulate_call_ends_at_once_when_its_caller_gives_up(procs, ros_client):
    """The main job's held-out runs end when its graph lost a node, not at the timeout."""
    import threading
    import time

    from itrs_ros.nodes.simulator_client import RosSimulator, SimulatorUnavailable
    from ros_harness import spun_node

    sim_proc = _sims(procs, [''])['']
    lost = threading.Event()
    with spun_node(ros_client, 'giving_up') as node:
        sim = RosSimulator(node, [], features_topic='sim/features', timeout=120.0, retries=1,
                           give_up=lambda: 'the graph lost its simulator' if lost.is_set()
                           else None)
        try:
            state = sim.state_id
            assert sim.simulate(state, 0).state_id == state
            sim_proc.send_signal(signal.SIGSTOP)          # alive and listed, never answering
            for commit in (False, True):                   # a trial; a commit (primary only)
                lost.clear()
                threading.Timer(1.0, lost.set).start()
                t0 = time.monotonic()
                with pytest.raises(SimulatorUnavailable, match='the graph lost its simulator'):
                    sim.simulate(state, 1, commit=commit)
                assert 0.9 < time.monotonic() - t0 < 10
        finally:
            sim_proc.send_signal(signal.SIGCONT)
        # the simulator serves on, after the calls given up on, which it answers first
        # while their caller is still there to match the answers (an answer to a caller
        # gone holds its service thread for the profile's 5 s max_blocking_time)
        lost.clear()
        assert sim.simulate(state, 0).state_id == state


def test_trials_left_unanswered_free_their_simulator(procs, ros_client):
    """A caller that stops waiting (closes the generator) leaves no simulator busy."""
    from itrs_ros.nodes.simulator_client import RosSimulator
    from ros_harness import spun_node

    sims = _sims(procs, ['', '/sim_1'])
    with spun_node(ros_client, 'leaving') as node:
        sim = RosSimulator(node, [], simulators=('', '/sim_1'), features_topic='sim/features',
                           timeout=120.0, retries=1)
        try:
            assert ros_client.spin_until(
                lambda: all(ep.simulate.service_is_ready() for ep in sim.endpoints), 30)
            state = sim.reset(3)                      # its spec lets /sim_1 serve it too
            sims['/sim_1'].send_signal(signal.SIGSTOP)
            trials = sim.simulate_many(state, [0, 1])  # one to each simulator
            first = next(trials)
            assert first.state_id == state
            assert any(ep.busy for ep in sim.endpoints)   # the stopped one still has its own
            trials.close()
            assert not any(ep.busy for ep in sim.endpoints)
        finally:
            sims['/sim_1'].send_signal(signal.SIGCONT)


def test_a_primary_whose_activation_went_unheard_is_found_active_by_asking(procs, ros_client):
    """
    A restarted simulator's activation event can go out before its caller matched it.

    The event is volatile; the retry then waited the whole set_aside (150 s in a CI
    run). The caller also asks sim/describe, which only an active simulator answers.
    """
    import time

    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState
    from itrs_ros.nodes.simulator_client import RosSimulator
    from ros_harness import spun_node

    _sims(procs, [''])
    with spun_node(ros_client, 'probing') as node:
        sim = RosSimulator(node, [], features_topic='sim/features', timeout=30.0, retries=1,
                           quarantine=60.0)
        assert sim.state_id                            # the primary answers
        primary = sim.primary
        primary.activated.clear()                      # as if its activation went unheard
        t0 = time.monotonic()
        assert sim.wait_active(primary, 60.0)
        assert time.monotonic() - t0 < 5

        def change(label):
            request = ChangeState.Request(transition=Transition(label=label))
            return ros_client.request(ChangeState, '/simulator/change_state', request).success
        assert change('deactivate')                    # inactive: describe is refused
        primary.activated.clear()
        t0 = time.monotonic()
        assert not sim.wait_active(primary, 3.0)
        assert 2.9 < time.monotonic() - t0 < 6
        assert change('activate')                      # heard, or found by asking
        assert sim.wait_active(primary, 30.0)
