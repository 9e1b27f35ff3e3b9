"""
Every node stops with exit code 0 and no traceback under quick repeated signals.

``timeout -s INT 20 ros2 launch ...`` sends one SIGINT to launch and one to the
process group, and launch forwards its own: a node gets two or three signals within
milliseconds. They may come while the process imports, while the node is built,
while it spins, or while a TrainStep is storing outcomes; none of that may show a
traceback, and nothing the node acknowledged may be lost.
"""

from pathlib import Path
import signal
import time

import pytest
from ros_harness import RosProcess, send_goal, train_goal

pytestmark = pytest.mark.ros

GAP = 0.05     # s between the signals of one burst

# How to start each node on its own, and the line it prints once it is up.
NODES = {
    'simulator': (['-p', 'backend:=trailer', '-p', 'n_boxes:=300'], 'ready'),
    'perception': ([], 'ready'),
    'decision': (['-p', 'policy_path:={tmp}/missing_policy.json'], 'ready'),
    'episode_recorder': (['-p', 'bag_path:={tmp}/bag'], 'recording'),
    'trainer': (['-p', 'store_path:={tmp}/store.sqlite', '-p', 'policy_path:={tmp}/policy.json'],
                'ready'),
}


def _burst(proc: RosProcess, sig: int, count: int) -> None:
    for _ in range(count):
        proc.send_signal(sig)
        time.sleep(GAP)


def _assert_clean_exit(proc: RosProcess) -> None:
    code = proc.wait(timeout=30)
    assert code == 0, f'{proc.name} exited with {code}:\n{proc.output()[-3000:]}'
    assert 'Traceback' not in proc.output(), proc.output()[-3000:]
    assert 'KeyboardInterrupt' not in proc.output(), proc.output()[-3000:]
    assert 'never retrieved' not in proc.output(), proc.output()[-3000:]


def _start(procs, tmp_path, executable):
    args, _ = NODES[executable]
    return procs.start([executable, '--ros-args', *(a.format(tmp=tmp_path) for a in args)],
                       name=executable)


@pytest.mark.parametrize('sig,count', [(signal.SIGINT, 2), (signal.SIGTERM, 3)],
                         ids=['2xSIGINT', '3xSIGTERM'])
@pytest.mark.parametrize('executable', sorted(NODES))
def test_running_node_stops_cleanly_on_a_burst_of_signals(executable, sig, count, procs, tmp_path):
    proc = _start(procs, tmp_path, executable)
    proc.wait_for(NODES[executable][1], timeout=90)
    _burst(proc, sig, count)
    _assert_clean_exit(proc)


def _wait_until_loaded(proc: RosProcess, library: str, timeout: float = 30.0) -> None:
    """Wait until the process has mapped ``library``: it runs the package's code."""
    maps = f'/proc/{proc.pid}/maps'
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        try:
            with open(maps) as f:
                if library in f.read():
                    return
        except OSError:
            pass
        assert proc.proc.poll() is None, proc.output()[-3000:]
        time.sleep(0.005)
    raise AssertionError(f'{proc.name} did not load {library} within {timeout} s')


@pytest.mark.parametrize('delay', [0.0, 0.15, 0.4, 0.8])
def test_simulator_stops_cleanly_when_signalled_while_starting(delay, procs, tmp_path):
    """
    Two SIGINTs while the node starts: its imports, rclpy's init, the trailer build.

    The clock starts once rclpy's library is loaded (the package's code runs): the
    interpreter's own start, before any of it, is out of the package's reach.
    """
    proc = _start(procs, tmp_path, 'simulator')
    _wait_until_loaded(proc, '_rclpy_pybind11')
    time.sleep(delay)
    _burst(proc, signal.SIGINT, 2)
    _assert_clean_exit(proc)
    assert 'ready' not in proc.output() or delay > 0.0


def test_recorder_closes_its_bag_on_a_burst_of_signals(procs, tmp_path):
    from itrs_ros.tools.bag import read_messages

    procs.start(['simulator', '--ros-args', '-p', 'backend:=synthetic'],
                name='sim').wait_for('ready', 60)
    bag = tmp_path / 'bag'
    rec = procs.start(['episode_recorder', '--ros-args', '-p', f'bag_path:={bag}',
                       '-p', 'topics:=[/sim/features]'], name='recorder')
    rec.wait_for('first message on /sim/features', 60)
    _burst(rec, signal.SIGINT, 2)
    _assert_clean_exit(rec)
    assert (bag / 'metadata.yaml').is_file()
    assert [t for t, _, _ in read_messages(bag)] == ['/sim/features']


TRAINER_ARGS = ['-p', 'features_topic:=sim/features',
                '-p', 'actions:=[action_0, action_1, action_2]',
                '-p', 'binariser:=identity', '-p', 'epsilon:=0.35', '-p', 'delta:=0.05',
                '-p', 'max_depth:=2', '-p', 'lam:=0.005', '-p', 'simulate_timeout:=20.0']


@pytest.mark.parametrize('via', ['service', 'action'])
def test_trainer_stops_cleanly_during_a_train_step_and_keeps_what_it_published(
        via, procs, ros_client, tmp_path):
    from itrs_msgs.msg import Outcome
    from itrs_msgs.srv import TrainStep
    from itrs_ros.core.store import Store
    from itrs_ros.nodes.ros_common import event_qos

    procs.start(['simulator', '--ros-args', '-p', 'backend:=synthetic', '-p', 'seed:=2'],
                name='sim').wait_for('ready', 60)
    store_path = tmp_path / 'store.sqlite'
    trainer = procs.start(['trainer', '--ros-args', '-p', f'store_path:={store_path}',
                           '-p', f'policy_path:={tmp_path / "policy.json"}', *TRAINER_ARGS],
                          name='trainer')
    trainer.wait_for('ready', 60)
    published = []
    ros_client.node.create_subscription(Outcome, 'itrs/outcomes', published.append, event_qos())
    if via == 'service':
        client = ros_client.node.create_client(TrainStep, 'itrs/train_step')
        ros_client.wait_for_service(client, 30)
        future = client.call_async(TrainStep.Request(iterations=400))
    else:                                   # a Train goal: its execute callback is a task
        future = train_goal(ros_client, 400).get_result_async()
    assert ros_client.spin_until(lambda: len(published) >= 8, 60), trainer.output()[-2000:]
    assert not future.done(), 'the step ended before the signals: nothing was interrupted'
    _burst(trainer, signal.SIGINT, 2)
    _assert_clean_exit(trainer)
    ros_client.spin_until(lambda: False, 0.3)     # outcomes still on the wire
    with Store(store_path, readonly=True) as store:
        stored = {(s.outcome.state_id, s.outcome.action, s.outcome.committed)
                  for s in store.outcomes()}
    # every outcome the trainer announced is on disk
    missing = [(o.state_id, o.action) for o in published
               if (o.state_id, o.action, o.committed) not in stored]
    assert not missing, missing
    assert len(stored) >= len(published)


@pytest.mark.parametrize('via', ['service', 'action'])
def test_decision_stops_cleanly_during_an_episode(via, procs, ros_client, tmp_path):
    from std_srvs.srv import Trigger

    from itrs_msgs.msg import Decision
    from itrs_ros.nodes.ros_common import event_qos
    from test_decision_recorder import trailer_decision_graph

    decision = trailer_decision_graph(procs, tmp_path)
    decided = []
    ros_client.node.create_subscription(Decision, 'decision/action', decided.append, event_qos())
    if via == 'service':
        client = ros_client.node.create_client(Trigger, 'decision/run_episode')
        ros_client.wait_for_service(client, 30)
        future = client.call_async(Trigger.Request())
    else:                                 # an Unload goal: its execute callback is a task
        from itrs_msgs.action import Unload
        future = send_goal(ros_client, Unload, 'decision/unload',
                           Unload.Goal(max_steps=0)).get_result_async()
    assert ros_client.spin_until(lambda: len(decided) >= 3, 90), decision.output()[-2000:]
    assert not future.done(), 'the episode ended before the signals: nothing was interrupted'
    t0 = time.monotonic()
    _burst(decision, signal.SIGINT, 2)
    _assert_clean_exit(decision)
    assert time.monotonic() - t0 < 15.0


def test_decision_stops_at_once_while_its_episode_waits_for_features(procs, ros_client, tmp_path):
    """No perception runs: the episode waits for Features (a minute) when the signals come."""
    from std_srvs.srv import Trigger

    from test_decision_recorder import _trailer_policy

    _trailer_policy(tmp_path / 'policy.json')
    decision = procs.start(['decision', '--ros-args',
                            '-p', f'policy_path:={tmp_path / "policy.json"}'], name='decision')
    decision.wait_for('ready', 60)
    client = ros_client.node.create_client(Trigger, 'decision/run_episode')
    ros_client.wait_for_service(client, 30)
    future = client.call_async(Trigger.Request())
    ros_client.spin_until(lambda: future.done(), 1.5)
    assert not future.done(), 'the episode did not wait for Features'
    t0 = time.monotonic()
    _burst(decision, signal.SIGINT, 2)
    _assert_clean_exit(decision)
    assert time.monotonic() - t0 < 15.0


SIGNAL_WHILE_READING_ARGS = """
import os, signal, sys
from itrs_ros.nodes.node_main import run_node

def rows():
    os.kill(os.getpid(), signal.SIGINT)   # the stop arrives while --help is being composed
    yield ('x', 1, 'a parameter')

def never_built():
    raise AssertionError('the node was built after the stop')

sys.exit(run_node(never_built, prog='probe', description='probe', parameters=rows(),
                  argv=['probe']))
"""


def _run_cleanly(code: str):
    """Run a probe script; it must exit 0 with no traceback. Return its result."""
    import subprocess
    import sys

    done = subprocess.run([sys.executable, '-c', code], capture_output=True, text=True,
                          timeout=60)
    assert done.returncode == 0, done.stderr
    assert 'Traceback' not in done.stderr and 'KeyboardInterrupt' not in done.stderr, \
        done.stderr
    return done


def test_a_stop_while_the_command_line_is_read_exits_cleanly():
    _run_cleanly(SIGNAL_WHILE_READING_ARGS)


SIGNAL_WHERE_PYTHON_IGNORES_EXCEPTIONS = """
import os, signal, sys, time, weakref
from itrs_ros.nodes.node_main import run_node

class Thing:
    pass

def lock_released(_ref):
    # An exception raised in a weakref callback is reported as unraisable and dropped,
    # as in the callback of an import's module lock, where a stop was seen to land.
    os.kill(os.getpid(), signal.SIGINT)
    for _ in range(100000):
        pass

def build():
    thing = Thing()
    ref = weakref.ref(thing, lock_released)
    del thing
    time.sleep(5)                       # the build goes on, a trailer settling
    print('built on after the stop', flush=True)
    raise AssertionError('the node was built after the stop')

sys.exit(run_node(build, prog='probe', description='probe', argv=['probe']))
"""


def test_a_stop_landing_where_python_ignores_exceptions_still_stops_the_build():
    assert 'built on' not in _run_cleanly(SIGNAL_WHERE_PYTHON_IGNORES_EXCEPTIONS).stdout


# A teardown that hangs: once inside a function whose code is rclpy's (by its file name,
# as rclpy's destroy_node is when the middleware's destruction hangs under it), once in
# the project's own code, once in C with the GIL held, once not at all; each in a block
# of the node's own teardown and in one of the middleware's alone.
_TEARDOWN = """
import sys, time
from itrs_ros.nodes import node_main
where, middleware = sys.argv[1], sys.argv[2] == 'middleware'
margin = float(sys.argv[3]) if len(sys.argv) > 3 else node_main.UNBOUND_MARGIN

if where == 'gil':
    import ctypes
    # libc's sleep called through PyDLL keeps the GIL, as a thread stuck in C may
    hold_gil = ctypes.PyDLL(None).sleep
code = compile('def destroy_node():\\n    time.sleep(30)\\n',
               '/x/rclpy/node.py' if where == 'rclpy' else '/x/itrs_ros/node.py', 'exec')
space = {'time': time}
exec(code, space)
sys.stdout.write('said before the teardown')   # no newline: it waits in the buffer
with node_main.bounded_teardown(0.5, middleware=middleware, margin=margin):
    if where == 'gil':
        hold_gil(30)
    elif where != 'none':
        space['destroy_node']()
print(' returned', flush=True)
"""


@pytest.mark.parametrize('where, code, said', [
    ('rclpy', 0, 'rclpy did not finish destroying the node within 0.5 s (stuck in destroy_node'),
    ('project', 1, 'teardown: still running after 0.5 s; every thread'),
    ('gil', 1, 'Timeout (0:00:05.500000)!'),
    ('none', 0, ''),
])
def test_a_teardown_that_hangs_ends_the_process_and_says_where(where, code, said):
    done = _hang(where, 'own')
    assert done.returncode == code, done.stderr
    if said:
        assert said in done.stderr and 'returned' not in done.stdout, done.stderr
    else:
        assert done.stdout.strip() == 'said before the teardown returned' and done.stderr == ''
    if where == 'project':
        assert 'File "/x/itrs_ros/node.py", line 2 in destroy_node' in done.stderr
    if where == 'gil':                  # the timer never had its turn
        assert 'teardown:' not in done.stderr, done.stderr


@pytest.mark.parametrize('where, margin, said', [
    ('rclpy', 5.0, 'rclpy did not finish destroying the node within 0.5 s (stuck in destroy_node'),
    ('project', 5.0,
     'rclpy did not finish destroying the node within 0.5 s (stuck in destroy_node'),
    ('gil', 5.0, 'teardown: the middleware held the interpreter for 5.5 s destroying the node, '
                 'which had released what it holds; exit: Success'),
    # the margin node_main gives the middleware's part
    ('gil', 1.0, 'teardown: the middleware held the interpreter for 1.5 s destroying the node'),
    ('none', 5.0, ''),
])
def test_a_middleware_teardown_that_hangs_ends_the_process_with_0_even_with_the_gil_held(
        where, margin, said):
    t0 = time.monotonic()
    done = _hang(where, 'middleware', margin)
    if where == 'gil':
        assert time.monotonic() - t0 < margin + 4.5, 'the GIL-free timer came late'
    assert done.returncode == 0, done.stderr
    assert done.stdout.startswith('said before the teardown'), done.stdout
    if said:
        assert said in done.stderr and 'returned' not in done.stdout, done.stderr
        assert 'Timeout' not in done.stderr and 'every thread' not in done.stderr
    else:
        assert done.stdout.strip() == 'said before the teardown returned' and done.stderr == ''


def _hang(where: str, block: str, margin: float = 5.0):
    import os
    import subprocess
    import sys
    # buffered, as a node started without scripts/env.sh (ros2 run) writes its output
    env = {k: v for k, v in os.environ.items() if k != 'PYTHONUNBUFFERED'}
    t0 = time.monotonic()
    done = subprocess.run([sys.executable, '-c', _TEARDOWN, where, block, str(margin)],
                          capture_output=True, text=True, timeout=60, env=env)
    assert time.monotonic() - t0 < 20          # well before the 30 s the block would take
    return done


_CLIENT_CLOSE = """
import ctypes, sys
sys.path.insert(0, sys.argv[1])
import ros_harness
client = ros_harness.RosClient(int(sys.argv[2]))
if sys.argv[3] == 'gil':
    # libc's sleep called through PyDLL keeps the GIL, as Fast DDS's spin does
    client.node.destroy_node = lambda: ctypes.PyDLL(None).sleep(30)
client.close(bound=1.0)
print('returned', flush=True)
"""


@pytest.mark.parametrize('where', ['gil', 'none'])
def test_a_test_clients_teardown_stuck_with_the_gil_held_ends_its_process_with_a_message(
        domain_id, where):
    import subprocess
    import sys

    from ros_harness import ros_env
    t0 = time.monotonic()
    done = subprocess.run([sys.executable, '-c', _CLIENT_CLOSE, str(Path(__file__).parent),
                           str(domain_id), where], capture_output=True, text=True,
                          timeout=60, env=ros_env(domain_id))
    if where == 'gil':
        assert time.monotonic() - t0 < 15, 'the timer came late'     # the block takes 30 s
        assert done.returncode == 1 and 'returned' not in done.stdout, done
        assert 'test client: the middleware held the interpreter for 1 s' in done.stderr, done
    else:
        # Fast DDS may log to stdout too (a shared-memory port another process held)
        assert done.returncode == 0 and done.stdout.splitlines()[-1:] == ['returned'], done
        assert 'held the interpreter' not in done.stderr, done


def test_the_launcher_watch_follows_the_named_process_wherever_it_stands():
    import os
    import subprocess

    from itrs_ros.nodes.node_main import PARENT_PID_VAR, ParentWatch
    assert not ParentWatch({}).gone()                         # not started by a launcher
    launcher = subprocess.Popen(['sleep', '30'])      # alive, though not this one's parent
    try:
        env = {PARENT_PID_VAR: str(launcher.pid), 'OTHER': '1'}
        watch = ParentWatch(env)
        assert env == {'OTHER': '1'}            # not handed on to what the node starts
        assert watch.parent == launcher.pid and watch.parent != os.getppid()
        assert not watch.gone()
        launcher.kill()
        deadline = time.monotonic() + 5
        while not watch.gone() and time.monotonic() < deadline:   # a zombie, unreaped
            time.sleep(0.01)
        assert watch.gone()
        launcher.wait(timeout=10)
        assert watch.gone()
        # gone before the node came to watch it (during its build)
        assert ParentWatch({PARENT_PID_VAR: str(launcher.pid)}).gone()
    finally:
        launcher.kill()
        launcher.wait(timeout=10)


# A managed node with an action server, whose process lives on after run_node returns.
_DEPARTS = """
import time
from itrs_msgs.action import Train
from itrs_ros.nodes.goals import goal_server
from itrs_ros.nodes.managed import ManagedNode
from itrs_ros.nodes.node_main import run_node

class Probe(ManagedNode):
    def __init__(self):
        super().__init__('departure_probe', [])
        goal_server(self, Train, 'probe_train', lambda handle: None, lambda goal: None)
        self.autostart()
        print('ready', flush=True)

    def configure(self):
        pass

    def release(self):
        pass

print('returned', run_node(Probe, prog='probe', description='probe', argv=['probe']),
      flush=True)
time.sleep(60)
"""


def test_a_stopped_node_leaves_the_graph_before_its_process_ends(procs, ros_client):
    # rclpy's destroy_node leaves a lifecycle node's state machine and its action
    # servers alive; they hold the node, which then left only with the interpreter's
    # finalization, outside the bounds of the stop.
    import sys

    def listed():
        return 'departure_probe' in [name for name, _ns in
                                     ros_client.node.get_node_names_and_namespaces()]

    probe = procs.start([sys.executable, '-c', _DEPARTS], name='probe')
    probe.wait_for('ready', timeout=60)
    assert ros_client.spin_until(listed, 20), 'the probe never showed in the graph'
    probe.send_signal(signal.SIGINT)
    probe.wait_for('returned 0', timeout=30)
    assert ros_client.spin_until(lambda: not listed(), 10), (
        'the node is still in the graph 10 s after it was destroyed')
    assert probe.proc.poll() is None            # left before the process ended
    probe.proc.kill()                           # it ignores signals once stopped
