"""
itrs_cli makes the graph's service calls from a shell, and shows a policy in words.

Its exit codes say whether the service answered success.
"""

import json

import pytest

pytestmark = pytest.mark.ros


def _cli(procs, *args, timeout=60):
    proc = procs.start(['itrs_cli', '--timeout', '30', *args],
                       name=f'cli_{args[0]}_{len(procs.procs)}')
    code = proc.wait(timeout=timeout)
    return code, proc.stdout(), proc.stderr()


def test_reset_and_simulate_through_the_cli(procs):
    procs.start(['simulator', '--ros-args', '-p', 'backend:=synthetic'],
                name='sim').wait_for('ready', 60)
    code, out, _ = _cli(procs, 'reset', '--seed', '3')
    assert code == 0, out
    reset = json.loads(out)
    assert reset['success'] and reset['state_id'] > 0
    code, out, _ = _cli(procs, 'simulate', '--state', str(reset['state_id']), '--action', '2')
    assert code == 0 and 0.0 <= json.loads(out)['reward'] <= 1.0
    code, out, _ = _cli(procs, 'simulate', '--state', str(reset['state_id']), '--action', '9')
    assert code == 1 and 'unknown action 9' in json.loads(out)['message']


def test_describe_says_how_many_physics_runs_the_pybullet_simulator_has_made(procs):
    procs.start(['simulator', '--ros-args', '-p', 'n_boxes:=30', '-p', 'seed:=2'],
                name='sim').wait_for('ready', 120)

    def described():
        code, out, _ = _cli(procs, 'describe')
        assert code == 0, out
        return json.loads(out)['message']

    before = described()
    assert before['backend'] == 'trailer' and before['physics_runs'] == 0
    state = str(before['state_id'])
    for action in ('0', '1', '0'):                # the second trial of action 0 is held
        code, out, _ = _cli(procs, 'simulate', '--state', state, '--action', action)
        assert code == 0, out
    code, out, _ = _cli(procs, 'simulate', '--state', state, '--action', '1', '--commit')
    assert code == 0, out                         # the commit reuses the trial's run
    after = described()
    assert after['physics_runs'] == 2 and after['state_id'] == json.loads(out)['next_state_id']


def test_lifecycle_reports_the_state_and_runs_a_transition(procs):
    procs.start(['simulator', '--ros-args', '-p', 'backend:=synthetic', '-p', 'autostart:=false',
                 '-r', '__ns:=/sim_1'], name='sim').wait_for('unconfigured', 60)
    code, out, _ = _cli(procs, 'lifecycle', '--node', '/sim_1/simulator')
    assert code == 0 and json.loads(out)['state'] == 'unconfigured'
    assert json.loads(out)['transitions'] == ['configure', 'shutdown']
    code, out, _ = _cli(procs, 'lifecycle', '--node', '/sim_1/simulator', 'activate')
    assert code == 1 and json.loads(out)['state'] == 'unconfigured'      # not from here
    for transition, state in [('configure', 'inactive'), ('activate', 'active')]:
        code, out, _ = _cli(procs, 'lifecycle', '--node', '/sim_1/simulator', transition)
        assert code == 0 and json.loads(out)['state'] == state, out
    code, out, _ = _cli(procs, '--namespace', '/sim_1', 'simulate', '--state', '0',
                        '--action', '0')
    assert code == 0 and json.loads(out)['action_name'] == 'action_0', out
    code, out, _ = _cli(procs, '--namespace', '/sim_1', 'lifecycle', 'deactivate')
    assert code == 0 and json.loads(out)['node'] == '/sim_1/simulator', out
    absent = procs.start(['itrs_cli', '--timeout', '2', 'lifecycle', 'configure'],
                         name='cli_no_node')
    assert absent.wait(timeout=30) == 3                   # no /simulator here
    assert '/simulator/change_state' in absent.stderr() and 'Traceback' not in absent.stderr()


def test_manage_moves_every_managed_node_and_says_whether_all_are_active(procs):
    import signal
    import time

    procs.start(['simulator', '--ros-args', '-p', 'backend:=synthetic', '-p', 'autostart:=false'],
                name='sim').wait_for('unconfigured', 60)
    procs.start(['lifecycle_manager', '--ros-args', '-p', 'node_names:=[simulator]'],
                name='manager').wait_for('ready: startup', 60)
    code, out, _ = _cli(procs, 'manage', 'is-active')
    assert code == 0 and json.loads(out)['message'] == {'/simulator': 'active'}, out
    code, out, _ = _cli(procs, 'manage', 'pause')
    assert code == 0 and 'deactivate /simulator' in json.loads(out)['message'], out
    code, out, _ = _cli(procs, 'manage', 'is-active')
    assert code == 1 and json.loads(out)['message'] == {'/simulator': 'inactive'}, out
    code, out, _ = _cli(procs, 'manage', 'resume')
    assert code == 0, out

    # a server that goes away under a call: the wait ends at once, not after --timeout
    idle = procs.start(['lifecycle_manager', '--ros-args', '-r', '__node:=idle_manager',
                        '-p', 'node_names:=[nowhere]', '-p', 'autostart:=false',
                        '-p', 'find_timeout:=120.0'], name='idle_manager')
    idle.wait_for('managing /nowhere', 60)
    call = procs.start(['itrs_cli', '--timeout', '120', 'manage', 'startup',
                        '--manager', 'idle_manager'], name='cli_gone')
    idle.wait_for('startup requested', 60)   # the call is under way: it waits for /nowhere
    assert call.proc.poll() is None
    t0 = time.monotonic()
    assert idle.stop(signal.SIGINT) == 0, idle.output()
    assert call.wait(timeout=30) == 3
    assert time.monotonic() - t0 < 10
    assert 'idle_manager/manage_nodes went away before it answered' in call.stderr()

    # one killed and started again at once (a respawn): the dead one stays listed for
    # its DDS lease (about 20 s), so the new one beside it is what ends the wait
    idle_args = idle.cmd[:]
    idle = procs.start(idle_args, name='idle_manager_2')
    idle.wait_for('managing /nowhere', 60)
    call = procs.start(['itrs_cli', '--timeout', '120', 'manage', 'startup',
                        '--manager', 'idle_manager'], name='cli_restarted')
    # the request must be out first (a loaded machine starts the CLI late): sent after
    # the new server is listed, it would go to the new one, which waits for /nowhere
    idle.wait_for('startup requested', 60)
    assert call.proc.poll() is None
    idle.send_signal(signal.SIGKILL)
    procs.start(idle_args, name='idle_manager_3').wait_for('managing /nowhere', 60)
    t0 = time.monotonic()
    assert call.wait(timeout=30) == 3
    assert time.monotonic() - t0 < 10
    assert 'idle_manager/manage_nodes restarted before it answered: ask again' in call.stderr()


def _training_graph(procs, tmp_path):
    """Start a synthetic simulator and a trainer over it."""
    procs.start(['simulator', '--ros-args', '-p', 'backend:=synthetic'],
                name='sim').wait_for('ready', 60)
    procs.start(['trainer', '--ros-args', '-p', f'store_path:={tmp_path / "store.sqlite"}',
                 '-p', f'policy_path:={tmp_path / "policy.json"}',
                 '-p', 'features_topic:=sim/features', '-p', 'binariser:=identity'],
                name='trainer').wait_for('ready', 60)


def _final_json(out: str) -> dict:
    """Return the indented JSON a command prints last (after any feedback lines)."""
    return json.loads(out[out.index('{\n'):])


def test_train_with_feedback_prints_each_iteration_and_ctrl_c_cancels(procs, tmp_path):
    import signal

    _training_graph(procs, tmp_path)
    cli = procs.start(['itrs_cli', '--timeout', '60', 'train', '-k', '1000', '--feedback'],
                      name='cli_train_goal')
    cli.wait_for('"iterations_done": 5,', 60)
    cli.send_signal(signal.SIGINT)
    assert cli.wait(timeout=60) == 0, cli.output()[-3000:]
    out = cli.stdout()
    lines = out.splitlines()
    feedback = [json.loads(ln) for ln in lines if ln.startswith('{"iterations_done"')]
    result = _final_json(out)
    assert result['status'] == 'CANCELED' and result['message']['stopped'] == 'cancelled'
    assert 5 <= result['iterations_done'] < 1000
    done = result['iterations_done']
    assert [f['iterations_done'] for f in feedback] == list(range(1, done + 1))
    assert 'cancelling the goal' in cli.stderr() and 'Traceback' not in cli.output()


def test_a_goal_may_outlast_the_timeout_while_it_reports(procs, tmp_path):
    _training_graph(procs, tmp_path)
    # the timeout bounds the server's discovery too: 3 s was too short on a loaded machine
    cli = procs.start(['itrs_cli', '--timeout', '6', 'train', '-k', '1000', '--feedback'],
                      name='cli_long_goal')
    assert cli.wait(timeout=120) == 0, cli.output()[-3000:]
    out = cli.stdout()
    result = _final_json(out)
    assert result['status'] == 'SUCCEEDED' and result['iterations_done'] == 1000
    assert result['wall_seconds'] > 6, 'the goal was not longer than the timeout'


def test_episode_with_feedback_prints_each_action(procs, tmp_path):
    from test_decision_recorder import trailer_decision_graph

    trailer_decision_graph(procs, tmp_path, boxes=60)
    code, out, err = _cli(procs, 'episode', '--feedback', '--max-steps', '2', timeout=120)
    assert code == 0, err
    feedback = [json.loads(ln) for ln in out.splitlines() if ln.startswith('{"steps"')]
    result = _final_json(out)
    assert [f['steps'] for f in feedback] == [1, 2] and result['status'] == 'SUCCEEDED'
    assert result['steps'] == 2 and result['message']['steps'] == 2
    assert result['boxes_unloaded'] == feedback[-1]['boxes_unloaded']


def test_cli_times_out_cleanly_without_a_server(procs):
    proc = procs.start(['itrs_cli', '--timeout', '2', 'status'], name='cli_status')
    assert proc.wait(timeout=30) == 3
    assert 'not available within 2.0 s' in proc.stderr() and 'Traceback' not in proc.stderr()


def test_reset_dataset_asks_for_confirmation(procs):
    code, _, err = _cli(procs, 'reset-dataset')
    assert code == 2 and '--yes' in err


def _trained_policy(path):
    import numpy as np

    from itrs_ros.core.binarisers import ThermometerBinariser
    from itrs_ros.core.policy import Policy
    from itrs_ros.core.tree import fit

    rng = np.random.default_rng(1)
    X = rng.random((300, 65)).astype(np.float32)
    R = np.stack([X[:, 9], 1.0 - X[:, 9], 0.5 * np.ones(300)], axis=1)
    binariser = ThermometerBinariser(levels=2).fit(X)
    tree = fit(binariser.encode(X), R, lam=0.0005, max_depth=2)
    policy = Policy(tree, binariser, ('pick', 'sweep', 'sweep_long'), t=300, epsilon=0.35,
                    delta=0.05)
    policy.save_atomic(path)
    return Policy.load(path)


def test_policy_show_prints_every_split_and_leaf(procs, tmp_path):
    policy = _trained_policy(tmp_path / 'policy.json')
    assert policy.tree.n_leaves >= 2
    proc = procs.start(['itrs_cli', 'policy', 'show', '--policy', str(tmp_path / 'policy.json')],
                       name='cli_policy')
    assert proc.wait(timeout=60) == 0, proc.stderr()
    lines = proc.stdout().splitlines()
    assert policy.policy_id in lines[0]
    leaves = [ln.strip() for ln in lines if ln.strip().startswith('leaf ')]
    assert len(leaves) == policy.tree.n_leaves
    for (leaf_id, counts, _, action), line in zip(policy.tree.leaves(), leaves):
        assert line.startswith(f'leaf {leaf_id} -> {policy.action_names[action]} ')
        assert f'pick={int(counts[0])}' in line
    splits = [ln for ln in lines if 'split on depth[' in ln]
    assert len(splits) == policy.tree.n_leaves - 1         # a thermometer bit: input > threshold
    # depth is shown by indentation: a leaf under a split is indented further
    assert all(ln.startswith('  ') for ln in lines[3:])


def test_policy_show_without_a_policy_file_says_so(procs, tmp_path):
    proc = procs.start(['itrs_cli', 'policy', 'show', '--policy', str(tmp_path / 'none.json')],
                       name='cli_policy_missing')
    assert proc.wait(timeout=60) == 2
    assert 'no policy file' in proc.stderr() and 'Traceback' not in proc.stderr()


def test_record_closes_a_bag_and_starts_the_next_without_a_restart(procs, tmp_path):
    from itrs_ros.tools.bag import read_messages

    procs.start(['simulator', '--ros-args', '-p', 'backend:=synthetic'],
                name='sim').wait_for('ready', 60)
    recorder = procs.start(['episode_recorder', '--ros-args', '-p',
                            f'bag_path:={tmp_path / "one"}', '-p', 'topics:=[/sim/features]'],
                           name='recorder', cwd=tmp_path)
    recorder.wait_for('first message on /sim/features', 60)
    code, out, _ = _cli(procs, 'record', 'status')
    status = json.loads(out)['message']
    assert code == 0 and status['bag'] == str(tmp_path / 'one'), out
    assert status['counts']['/sim/features'] >= 1 and status['matched']['/sim/features'] == 1

    code, out, _ = _cli(procs, 'record', 'next', '--bag', str(tmp_path / 'two'))
    answer = json.loads(out)
    assert code == 0, out
    assert answer['closed'] == str(tmp_path / 'one') and answer['bag'] == str(tmp_path / 'two')
    assert answer['done'] == ['deactivate', 'cleanup', 'configure', 'activate']
    assert (tmp_path / 'one' / 'metadata.yaml').is_file()          # the first bag is complete
    # the new bag starts with the current (latched) state
    code, out, _ = _cli(procs, 'record', 'stop')
    assert code == 0 and json.loads(out)['message']['closed'], out
    assert len(list(read_messages(tmp_path / 'two', ['/sim/features']))) >= 1

    # a bag directory that exists is refused, with the reason, and the recorder stays up
    code, out, _ = _cli(procs, 'record', 'next', '--bag', str(tmp_path / 'one'))
    refused = json.loads(out)
    assert code == 1 and 'configure /episode_recorder failed' in refused['message'], out
    assert recorder.proc.poll() is None
    code, out, _ = _cli(procs, 'record', 'next')                      # a timestamped bag
    assert code == 0 and json.loads(out)['bag'].startswith(str(tmp_path / 'runs' / 'episode_'))
    assert recorder.stop() == 0, recorder.output()
    assert 'Traceback' not in recorder.output()
