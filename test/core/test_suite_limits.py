"""The suite's own bounds: every test ends, whatever holds the GIL, in a domain of its own."""

import configparser
from pathlib import Path
import re
import shutil

ROOT = Path(__file__).resolve().parents[2]


def _ini() -> configparser.SectionProxy:
    parser = configparser.ConfigParser()
    parser.read(ROOT / 'pytest.ini')
    return parser['pytest']


def test_the_gil_free_watchdog_ends_a_run_only_after_every_tests_own_limit():
    ini = _ini()
    assert ini.getboolean('faulthandler_exit_on_timeout')
    watchdog = float(ini['faulthandler_timeout'])
    limits = [float(ini['timeout'])]
    marker = re.compile(r'mark\.timeout\((\d+(?:\.\d+)?)')
    for path in (ROOT / 'test').rglob('test_*.py'):
        limits += [float(n) for n in marker.findall(path.read_text())]
    assert len(limits) > 1
    assert watchdog > max(limits), (watchdog, max(limits))
    # and within run_tests.sh's outer bound on the whole run
    outer = re.search(r'timeout --kill-after=\d+ (\d+)',
                      (ROOT / 'scripts' / 'run_tests.sh').read_text())
    assert outer and watchdog < float(outer.group(1))


def test_a_test_holding_the_gil_is_ended_by_the_watchdog_where_pytest_timeout_cannot(
        tmp_path):
    import subprocess
    import sys
    import time

    (tmp_path / 'test_hold.py').write_text(
        'import ctypes\n\n\ndef test_holds_the_gil():\n'
        '    ctypes.PyDLL(None).sleep(60)    # libc sleep, the GIL held throughout\n')
    ini = _ini()
    t0 = time.monotonic()
    done = subprocess.run(
        [sys.executable, '-m', 'pytest', '-q', '-p', 'no:cacheprovider', '-o', 'timeout=1',
         '-o', f"timeout_method={ini['timeout_method']}", '-o', 'faulthandler_timeout=3',
         '-o', f"faulthandler_exit_on_timeout={ini['faulthandler_exit_on_timeout']}",
         'test_hold.py'], cwd=tmp_path, capture_output=True, text=True, timeout=50)
    assert time.monotonic() - t0 < 40, done.stderr[-2000:]
    assert done.returncode == 1
    assert 'Timeout (0:00:03)!' in done.stderr and 'test_hold.py' in done.stderr


def test_the_suites_workers_draw_their_dds_domains_from_disjoint_blocks(monkeypatch):
    import ros_harness

    drawn = {}
    for workers in (2, 3, 4):
        monkeypatch.setenv('PYTEST_XDIST_WORKER_COUNT', str(workers))
        for w in range(workers):
            monkeypatch.setenv('PYTEST_XDIST_WORKER', f'gw{w}')
            ids = [ros_harness.next_domain_id(busy={}) for _ in range(230 // workers)]
            # a worker's consecutive tests get distinct domains until its block wraps
            assert len(set(ids)) == len(ids) and 1 <= min(ids) and max(ids) <= 230
            drawn[workers, w] = set(ids)
        for a in range(workers):
            for b in range(a):
                assert not drawn[workers, a] & drawn[workers, b], (workers, a, b)
    monkeypatch.delenv('PYTEST_XDIST_WORKER')
    alone = {ros_harness.next_domain_id(busy={}) for _ in range(230)}
    assert alone == set(range(1, 231))      # one process: every id but the main job's 0


def test_a_domain_a_running_process_was_started_on_is_passed_over(monkeypatch):
    import os
    import subprocess

    import ros_harness

    monkeypatch.setenv('PYTEST_XDIST_WORKER_COUNT', '4')
    monkeypatch.setenv('PYTEST_XDIST_WORKER', 'gw0')
    first, size = ros_harness._worker_block()
    # The suite's other worker may be running a graph on an id of this block.
    in_use = ros_harness.domains_in_use()
    free = next(d for d in range(first + size // 2, first + size) if d not in in_use)
    taken = [d for d in range(first, first + size) if d != free]
    # Every id of the block but one has a process on it, as a node left running would.
    squatters = {d: subprocess.Popen(['sleep', '60'], env={**os.environ, 'ROS_DOMAIN_ID': str(d)})
                 for d in taken}
    try:
        busy = ros_harness.domains_in_use()
        assert all(squatters[d].pid in busy.get(d, []) for d in taken)
        assert [ros_harness.next_domain_id() for _ in range(3)] == [free] * 3
    finally:
        for p in squatters.values():
            p.kill()
            p.wait(timeout=10)
    left = ros_harness.domains_in_use()
    assert not {p.pid for p in squatters.values()} & {p for ps in left.values() for p in ps}


_CRASHING_PARENT = """
import sys, time
sys.path.insert(0, sys.argv[1])
from pathlib import Path
import ros_harness
child = ros_harness.RosProcess(['sleep', '60'], {}, Path(sys.argv[2]), 'orphan')
print(child.pid, flush=True)
time.sleep(60)
"""


def _command(pid: int) -> str:
    try:
        with open(f'/proc/{pid}/comm') as f:
            return f.read().strip()
    except FileNotFoundError:
        return ''


def _running(pid: int) -> bool:
    try:
        with open(f'/proc/{pid}/stat') as f:
            return f.read().rsplit(')', 1)[1].split()[0] != 'Z'
    except FileNotFoundError:
        return False


def test_a_process_the_harness_started_dies_with_a_test_process_that_is_killed(tmp_path):
    import os
    import signal
    import subprocess
    import sys
    import time

    # A worker that faulthandler ends runs no teardown, as this parent does not.
    parent = subprocess.Popen([sys.executable, '-c', _CRASHING_PARENT, str(ROOT / 'test' / 'ros'),
                               str(tmp_path)], stdout=subprocess.PIPE, text=True)
    orphan = None
    try:
        orphan = int(parent.stdout.readline())
        # setpriv sets the signal, then execs: once the pid is the sleep, it is set
        deadline = time.monotonic() + 10
        while _command(orphan) != 'sleep' and time.monotonic() < deadline:
            time.sleep(0.01)
        assert _command(orphan) == 'sleep' and _running(orphan)
        parent.send_signal(signal.SIGKILL)
        parent.wait(timeout=10)
        deadline = time.monotonic() + 5
        while _running(orphan) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert not _running(orphan), f'sleep {orphan} outlived the test process that started it'
    finally:
        parent.kill()
        parent.wait(timeout=10)
        if orphan and _running(orphan):
            os.kill(orphan, signal.SIGKILL)


def test_a_process_left_running_that_stops_late_or_not_at_all_is_reported_with_its_output(
        tmp_path):
    import sys

    from ros_harness import ProcessGroup

    group = ProcessGroup(tmp_path, domain_id=1)
    deaf = group.start([sys.executable, '-c',
                        'import signal, time\n'
                        'signal.signal(signal.SIGINT, signal.SIG_IGN)\n'
                        "print('deaf and up', flush=True)\n"
                        'time.sleep(60)\n'], name='deaf')
    late = group.start([sys.executable, '-c',
                        'import signal, sys, time\n'
                        'signal.signal(signal.SIGINT, lambda *a: (time.sleep(1.5), '
                        "print('late, going', flush=True), sys.exit(0)))\n"
                        "print('late and up', flush=True)\n"
                        'time.sleep(60)\n'], name='late')
    group.start([sys.executable, '-c', 'import time; time.sleep(60)'], name='polite')
    bounded = group.start([sys.executable, '-c',
                           'import signal, sys, time\n'
                           'signal.signal(signal.SIGINT, lambda *a: (print("teardown: the '
                           'middleware held the interpreter for 3 s; exit", file=sys.stderr, '
                           'flush=True), sys.exit(0)))\n'
                           "print('bounded and up', flush=True)\n"
                           'time.sleep(60)\n'], name='bounded')
    deaf.wait_for('deaf and up', 20)
    late.wait_for('late and up', 20)
    bounded.wait_for('bounded and up', 20)
    reports = group.close(grace=4.0, slow=1.0, native_after=2.0)
    assert len(reports) == 3, reports
    took = re.match(r'late took (\d+\.\d) s to stop after SIGINT \(exit 0\)', reports[0])
    # Its handler sleeps 1.5 s; a loaded machine may add to that, never take from it.
    assert took and 1.4 <= float(took.group(1)) < 4.0, reports
    assert 'late, going' in reports[0]
    # A stop the node's own bound ended is reported, though it came at once.
    assert re.match(r'bounded stopped in \d\.\d s by its own bound on the stop \(exit 0\)',
                    reports[1]), reports
    assert 'teardown: the middleware held' in reports[1]
    assert reports[2].startswith('deaf still running 4 s after SIGINT, killed')
    assert 'deaf and up' in reports[2]
    # The one still running 2 s after the SIGINT has its native stacks in its report:
    # gdb's frames where gdb can attach, the reason where it cannot.
    assert 'native stacks' not in reports[0]
    native = reports[2].split('native stacks 2 s after SIGINT:\n', 1)[1]
    if shutil.which('gdb'):
        assert re.search(r'^#0 \S+', native, re.M) and 'Thread 1 ' in native, native
    else:
        assert native.startswith('(no native stacks'), native
    assert deaf.proc.poll() is not None
