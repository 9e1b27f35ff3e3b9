"""itrs_cli makes the graph's service calls from a shell, with exit codes that say
whether the service answered success."""

import json
import subprocess

import pytest

pytestmark = pytest.mark.ros


def _cli(procs, *args, timeout=60):
    proc = procs.start(['itrs_cli', '--timeout', '30', *args], name=f'cli_{args[0]}_{len(procs.procs)}')
    code = proc.wait(timeout=timeout)
    return code, proc.stdout(), proc.stderr()


def test_reset_and_simulate_through_the_cli(procs):
    procs.start(['simulator', '--ros-args', '-p', 'backend:=synthetic'], name='sim').wait_for('ready', 60)
    code, out, _ = _cli(procs, 'reset', '--seed', '3')
    assert code == 0, out
    reset = json.loads(out)
    assert reset['success'] and reset['state_id'] > 0
    code, out, _ = _cli(procs, 'simulate', '--state', str(reset['state_id']), '--action', '2')
    assert code == 0 and 0.0 <= json.loads(out)['reward'] <= 1.0
    code, out, _ = _cli(procs, 'simulate', '--state', str(reset['state_id']), '--action', '9')
    assert code == 1 and 'unknown action 9' in json.loads(out)['message']


def test_cli_times_out_cleanly_without_a_server(procs):
    proc = procs.start(['itrs_cli', '--timeout', '2', 'status'], name='cli_status')
    assert proc.wait(timeout=30) == 3
    assert 'not available within 2.0 s' in proc.stderr() and 'Traceback' not in proc.stderr()


def test_reset_dataset_asks_for_confirmation(procs):
    code, _, err = _cli(procs, 'reset-dataset')
    assert code == 2 and '--yes' in err
