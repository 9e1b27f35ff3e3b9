"""The README's main job end to end, small enough for the suite (about 10 s)."""

import json
import re
import sys

import pytest

pytestmark = pytest.mark.ros


def _report(job, out) -> str:
    """Give the job's output and the end of each node's log: what CI shows of a failure."""
    logs = [f'--- {log.name}\n{log.read_text(errors="replace")[-1500:]}'
            for log in sorted((out / 'logs').glob('*.log'))]
    return '\n'.join([job.output()[-4000:], *logs])


@pytest.mark.timeout(400)
def test_the_main_job_trains_scores_unloads_and_records(procs, tmp_path):
    from itrs_ros.core.policy import Policy
    from itrs_ros.tools.bag import outcomes, read_messages

    out = tmp_path / 'main'
    job = procs.start([sys.executable, '-m', 'itrs_ros.tools.main_job', '--out', str(out),
                       '--budget', '24', '--boxes', '40', '--eval-trailers', '1',
                       '--eval-states', '2', '--episode-steps', '4'], name='main_job')
    # 1 if a node did not exit 0
    assert job.proc.wait(timeout=360) == 0, _report(job, out)
    summary = json.loads((out / 'summary.json').read_text())

    training = summary['training']
    states = training['totals']['iterations']
    assert training['stopped'] == 'budget' and training['simulations'] == 24
    assert training['naive_simulations'] == 4 * states >= 24    # every action of every state
    # every physics run was published as an Outcome and recorded in the episode's bag
    recorded = outcomes(out / 'episode_bag')
    assert len(recorded) == training['simulations']
    assert len({(o.state_id, o.action) for o in recorded}) == len(recorded)
    # the simulator's own count of the actions it ran says the same, phase by phase
    assert training['simulator_counted'] == training['simulations']

    held_out = summary['held_out']
    assert held_out['states'] == 2 and held_out['simulations'] == 2 * 4
    assert held_out['simulator_counted'] == 2 * 4      # each best action's commit reused
    assert 0.0 < held_out['reward_pct'] <= 100.0
    assert set(held_out['always_reward_pct']) == {'pick', 'pick_low', 'sweep', 'sweep_long'}

    episode = summary['episode']
    assert 1 <= episode['steps'] <= 4 and sum(episode['actions'].values()) == episode['steps']
    assert episode['simulator_counted'] == episode['steps']
    decided = [m for topic, _, m in read_messages(out / 'episode_bag', ['/decision/action'])]
    policy = Policy.load(training['policy_path'])
    assert list(policy.action_names) == ['pick', 'pick_low', 'sweep', 'sweep_long']
    assert {d.policy_id for d in decided[-episode['steps']:]} == {policy.policy_id}
    # the trainer's /diagnostics, once a second: the pool's health beside the episode
    health = [m for _, _, m in read_messages(out / 'episode_bag', ['/diagnostics'])]
    assert health, 'no /diagnostics in the bag'
    names = {s.name for m in health for s in m.status}
    # every node of the graph reports its own status
    assert {'trainer: simulator /', 'trainer: training', 'simulator: physics',
            'perception: features', 'decision: policy'} <= names, names
    # the simulator's own status counts on through the episode's runs
    sim_runs = [int(v.value) for m in health for s in m.status if s.name == 'simulator: physics'
                for v in s.values if v.key == 'physics_runs']
    assert max(sim_runs) == training['simulations'] + held_out['simulations'] + episode['steps']
    runs = [int(v.value) for m in health for s in m.status if s.name == 'trainer: training'
            for v in s.values if v.key == 'physics_runs' and v.value.isdigit()]
    assert runs and max(runs) <= training['simulations']
    # Foxglove reads every topic of the bag, /diagnostics too, from the schemas it carries
    from test_decision_recorder import _assert_foxglove_decodes
    by_topic: dict = {}
    for topic, _, msg in read_messages(out / 'episode_bag'):
        by_topic.setdefault(topic, []).append(msg)
    _assert_foxglove_decodes(out / 'episode_bag', by_topic)
    assert 'total' in job.stdout() and 'node exit codes' in job.stdout()
    assert f"the simulator counted {training['simulations']} physics runs;" in job.stdout()


def _kill_trainer(out):
    import os
    import signal
    trainer = [int(p) for p in os.popen("pgrep -f 'lib/itrs_ros/trainer'").read().split()
               if f'{out}' in open(f'/proc/{p}/cmdline').read()]
    assert len(trainer) == 1, trainer
    os.kill(trainer[0], signal.SIGKILL)


@pytest.mark.timeout(300)
def test_a_respawned_trainer_gets_its_step_again_and_one_gone_for_good_ends_the_job(
        procs, tmp_path):
    import time

    import yaml
    from itrs_ros.tools.main_job import ROOT

    config = yaml.safe_load((ROOT / 'config' / 'graph.yaml').read_text())
    config['itrs_bringup']['ros__parameters'].update(
        respawn=['simulator', 'trainer'], respawn_delay=0.5, respawn_max_retries=1)
    (tmp_path / 'graph.yaml').write_text(yaml.safe_dump(config))
    out = tmp_path / 'main'
    job = procs.start([sys.executable, '-m', 'itrs_ros.tools.main_job', '--out', str(out),
                       '--config', str(tmp_path / 'graph.yaml'), '--budget', '400',
                       '--boxes', '40', '--chunk', '2'], name='main_job')
    job.wait_for(r'physics runs=', 180)                 # training is under way
    _kill_trainer(out)
    # respawned, it resumes from its store; the step it lost is sent to it again
    job.wait_for(r'itrs/train_step restarted before it answered: sending it again', 60)
    steps = job.output().count('physics runs=')
    assert job.proc.poll() is None
    assert 'Traceback' not in job.output()
    deadline = time.monotonic() + 60
    while job.output().count('physics runs=') == steps:
        assert time.monotonic() < deadline, job.output()[-4000:]
        time.sleep(0.2)
    # the trainer's store held every run: the count goes on, it does not start again
    runs = [int(r) for r in re.findall(r'physics runs= *(\d+)', job.output())]
    assert runs == sorted(runs) and runs[-1] > runs[0], runs

    # its last respawn spent, a TrainStep would never be answered (it waited up to an
    # hour): the job gives up at once
    _kill_trainer(out)
    t0 = time.monotonic()
    assert job.proc.wait(timeout=60) == 1, job.output()[-4000:]
    assert time.monotonic() - t0 < 30
    assert 'node trainer exited with code -9 after its last respawn' in job.output(), \
        job.output()[-4000:]
    assert 'Traceback' not in job.output()
