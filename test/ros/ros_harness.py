"""
Helpers for tests that run real ROS 2 processes over DDS.

Every test gets its own ROS_DOMAIN_ID and discovery limited to this machine; every
process it starts runs in its own session and is stopped at the end (SIGINT, then
SIGKILL to its process group) and is killed if the test process itself dies; every wait
is bounded.
"""

from __future__ import annotations

from contextlib import contextmanager
import itertools
import json
import os
from pathlib import Path
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from typing import Callable, Sequence
import weakref

# Fast DDS accepts domain ids 0..232; 0 is left to the main job. The suite's workers
# (pytest-xdist) each draw from their own block of ids, so two of them never share a
# domain; within a block a per-run offset keeps concurrent pytest runs apart.
_DOMAIN_COUNTER = itertools.count()
_DOMAIN_OFFSET = os.getpid() % 97


def _worker_block() -> tuple[int, int]:
    """Return (first id, size) of this process's block of domain ids."""
    worker = os.environ.get('PYTEST_XDIST_WORKER', '')
    workers = int(os.environ.get('PYTEST_XDIST_WORKER_COUNT', '1'))
    if not worker.startswith('gw') or workers < 2:
        return 1, 230
    size = 230 // workers
    return 1 + int(worker[2:]) % workers * size, size


def next_domain_id(busy: dict[int, list[int]] | None = None) -> int:
    """
    Return the next domain id of this worker's block not in use on this machine.

    An id some running process was started with (``busy``; default: those found now,
    :func:`domains_in_use`) is passed over: a node left running by hand
    (``ROS_DOMAIN_ID=N ros2 run ...``) would join the test's graph, serve its services
    beside the test's own nodes and answer in their place.
    """
    first, size = _worker_block()
    busy = domains_in_use() if busy is None else busy
    for _ in range(size):
        domain = first + (_DOMAIN_OFFSET + 37 * next(_DOMAIN_COUNTER)) % size
        if domain not in busy:
            return domain
        print(f'ROS_DOMAIN_ID={domain} passed over: pids {busy[domain]} run on it')
    return domain


def domains_in_use() -> dict[int, list[int]]:
    """Return {domain id: pids} of the processes here started with ROS_DOMAIN_ID set."""
    out: dict[int, list[int]] = {}
    for entry in os.scandir('/proc'):
        if not entry.name.isdigit() or int(entry.name) == os.getpid():
            continue
        try:
            value = environ_of(int(entry.name)).get('ROS_DOMAIN_ID', '')
        except OSError:             # gone, or another user's
            continue
        if value.strip().isdigit():
            out.setdefault(int(value), []).append(int(entry.name))
    return out


def child_pids(pid: int) -> list[int]:
    """Return the pids of process ``pid``'s children."""
    out = subprocess.run(['pgrep', '-P', str(pid)], capture_output=True, text=True, timeout=30)
    return [int(p) for p in out.stdout.split()]


def environ_of(pid: int) -> dict:
    """Return the environment process ``pid`` was started with."""
    with open(f'/proc/{pid}/environ', 'rb') as f:
        items = f.read().split(b'\0')
    return dict(i.decode(errors='replace').split('=', 1) for i in items if b'=' in i)


def ros_env(domain_id: int, extra: dict | None = None) -> dict:
    env = dict(os.environ)
    env['ROS_DOMAIN_ID'] = str(domain_id)
    env['ROS_AUTOMATIC_DISCOVERY_RANGE'] = 'LOCALHOST'
    env['PYTHONUNBUFFERED'] = '1'
    env['RCUTILS_COLORIZED_OUTPUT'] = '0'
    env.update(extra or {})
    return env


# A pytest worker ended by faulthandler or a crash runs no teardown: its children are
# killed with it (the kernel's parent-death signal, set by setpriv before it execs the
# command, so the pid stays the command's) instead of running on and joining later
# tests' graphs. The signal follows the thread that started the child: start processes
# from the test's own thread.
_DIE_WITH_PARENT = ['setpriv', '--pdeathsig', 'KILL', '--'] if shutil.which('setpriv') else []


class RosProcess:
    """A child process with its output captured to files and read back on demand."""

    def __init__(self, cmd: Sequence[str], env: dict, workdir: Path, name: str,
                 cwd: Path | None = None):
        self.cmd = list(cmd)
        self.name = name
        self.stdout_path = workdir / f'{name}.stdout'
        self.stderr_path = workdir / f'{name}.stderr'
        self._out = open(self.stdout_path, 'wb')
        self._err = open(self.stderr_path, 'wb')
        self.proc = subprocess.Popen(_DIE_WITH_PARENT + self.cmd, env=env, stdout=self._out,
                                     stderr=self._err, stdin=subprocess.DEVNULL,
                                     start_new_session=True, cwd=cwd)
        self.pid = self.proc.pid

    def stdout(self) -> str:
        return self.stdout_path.read_text(errors='replace')

    def stderr(self) -> str:
        return self.stderr_path.read_text(errors='replace')

    def output(self) -> str:
        return self.stdout() + self.stderr()

    def wait_for(self, pattern: str, timeout: float = 20.0, times: int = 1) -> re.Match:
        """
        Wait until ``pattern`` appears ``times`` times in stdout or stderr; return the last.

        Fails if the process dies first.
        """
        regex = re.compile(pattern)
        deadline = time.monotonic() + timeout

        def found():
            matches = list(regex.finditer(self.output()))
            return matches[times - 1] if len(matches) >= times else None

        while time.monotonic() < deadline:
            match = found()
            if match:
                return match
            if self.proc.poll() is not None:
                match = found()
                if match:
                    return match
                raise AssertionError(f'{self.name} exited with {self.proc.returncode} before '
                                     f'{pattern!r}:\n{self.output()[-3000:]}')
            time.sleep(0.05)
        raise AssertionError(
            f'{self.name}: no {pattern!r} within {timeout} s:\n{self.output()[-3000:]}')

    def wait(self, timeout: float = 20.0) -> int:
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired as exc:
            raise AssertionError(f'{self.name} still running after {timeout} s:\n'
                                 f'{self.output()[-3000:]}') from exc

    def send_signal(self, sig: int) -> None:
        if self.proc.poll() is None:
            os.kill(self.pid, sig)

    def stop(self, sig: int = signal.SIGINT, timeout: float = 30.0) -> int:
        """
        Send ``sig`` and wait for the exit code (SIGKILL after ``timeout``).

        The timeout exceeds the nodes' 20 s grace for running callbacks at shutdown.
        """
        self.send_signal(sig)
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            # Every node prints its thread stacks on SIGUSR1: say where it was stuck.
            self.send_signal(signal.SIGUSR1)
            time.sleep(1.0)
            self.kill()
            raise AssertionError(f'{self.name} ignored signal {sig} for {timeout} s:\n'
                                 f'{self.output()[-6000:]}')

    def kill(self) -> None:
        try:
            os.killpg(self.pid, signal.SIGKILL)
        except (ProcessLookupError, PermissionError):
            pass
        try:
            self.proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            pass

    def close(self) -> None:
        self.kill()
        self._out.close()
        self._err.close()


# Starts the command as its child and, as the processes' subreaper, collects the exit
# code of each process under it that ends (the launcher's orphans included), until none
# is left.
REAPER = """
import ctypes, os, subprocess, sys
ctypes.CDLL(None).prctl(36, 1, 0, 0, 0)          # PR_SET_CHILD_SUBREAPER
with open(sys.argv[1], 'wb') as out:
    launcher = subprocess.Popen(sys.argv[2:], stdout=out, stderr=subprocess.STDOUT)
print('launcher', launcher.pid, flush=True)
while True:
    try:
        pid, status = os.wait()
    except ChildProcessError:
        break
    print('exit', pid, os.waitstatus_to_exitcode(status), flush=True)
"""


def reaped_exit_codes(output: str) -> dict[int, int]:
    """Return {pid: exit code} of what :data:`REAPER` printed."""
    return {int(p): int(c) for p, c in re.findall(r'^exit (\d+) (-?\d+)$', output, re.M)}


def kill_the_launcher(procs: 'ProcessGroup', client: 'RosClient', cmd: Sequence[str],
                      names: Sequence[str], workdir: Path, timeout: float = 60.0):
    """
    Start launcher ``cmd`` under :data:`REAPER`, SIGKILL it once ``names`` are up.

    Wait until everything it started has ended (the nodes are not in the test's process
    groups: any left are killed). Return (the nodes' {pid: exit code}, their ROS logs'
    text, the launcher's pid).
    """
    logs = workdir / 'ros_log'
    out = workdir / 'launcher.out'
    reaper = procs.start([sys.executable, '-c', REAPER, str(out), *cmd], name='reaper',
                         env={'ROS_LOG_DIR': str(logs)})
    launcher = int(reaper.wait_for(r'launcher (\d+)').group(1))
    assert client.spin_until(lambda: set(names) <= set(client.node.get_node_names()),
                             timeout), out.read_text()[-3000:]
    nodes = child_pids(launcher)
    os.kill(launcher, signal.SIGKILL)                 # as the OOM killer would
    try:
        assert reaper.wait(timeout=timeout) == 0, reaper.output()
    finally:
        for pid in nodes:
            if os.path.exists(f'/proc/{pid}'):
                os.kill(pid, signal.SIGKILL)
    codes = reaped_exit_codes(reaper.stdout())
    assert codes.pop(launcher) == -signal.SIGKILL, reaper.output()
    assert set(codes) == set(nodes), (codes, nodes)
    said = ''.join(f.read_text() for f in logs.rglob('*.log'))
    return codes, said, launcher


class ProcessGroup:
    """All processes one test started; ``close`` kills whatever is left."""

    def __init__(self, workdir: Path, domain_id: int):
        self.workdir = workdir
        self.domain_id = domain_id
        self.procs: list[RosProcess] = []

    def start(self, cmd: Sequence[str], name: str | None = None,
              env: dict | None = None, cwd: Path | None = None) -> RosProcess:
        """Start ``cmd`` (in ``cwd``; default: this process's working directory)."""
        name = name or f'{Path(cmd[0]).name}_{len(self.procs)}'
        proc = RosProcess(cmd, ros_env(self.domain_id, env), self.workdir, name, cwd)
        self.procs.append(proc)
        return proc

    def close(self, grace: float = 20.0, slow: float = 5.0,
              native_after: float = 8.0) -> list[str]:
        """
        Stop what is still running with SIGINT, then kill what is left after ``grace`` s.

        Return a report for each process that took more than ``slow`` s to stop (its
        exit code and output's end) or was still running after ``grace`` s (its output's
        end, with the thread stacks it printed on SIGUSR1 before the kill). A test that
        ends with its nodes running says nothing about their stop; the reports make a
        stop that hangs there visible (the ``procs`` fixture warns). The grace outlasts
        a node's own bound on its stop (``node_main``: 10 s for what it holds, 2 s for
        the middleware's part, exit 0 after that), so a node's bound is seen at work;
        a stop that bound ended is reported however soon it came (its 'teardown:' line).
        A process still running ``native_after`` s after the SIGINT has its threads'
        native stacks taken with gdb (:func:`native_stacks`), where a teardown stuck in
        the middleware is; they go with its report, whatever its stop then does.

        A killed Fast DDS participant leaves its shared-memory segments in /dev/shm
        (about 0.5 MB each); over a suite that fills a container's 64 MB /dev/shm.
        """
        running = [p for p in self.procs if p.proc.poll() is None]
        for proc in running:
            proc.send_signal(signal.SIGINT)
        start = time.monotonic()
        took: dict[RosProcess, float] = {}
        native: dict[RosProcess, str] | None = None
        while len(took) < len(running) and time.monotonic() - start < grace:
            for proc in running:
                if proc not in took and proc.proc.poll() is not None:
                    took[proc] = time.monotonic() - start
            if native is None and time.monotonic() - start >= native_after:
                native = {p: native_stacks(p.proc.pid) for p in running
                          if p not in took and p.proc.poll() is None}
            time.sleep(0.05)
        stuck = [p for p in running if p not in took]
        for proc in stuck:
            proc.send_signal(signal.SIGUSR1)
        if stuck:
            time.sleep(1.0)

        def stacks(p):
            return (f'\nnative stacks {native_after:g} s after SIGINT:\n{native[p]}'
                    if native and p in native else '')

        reports = [f'{p.name} took {took[p]:.1f} s to stop after SIGINT (exit '
                   f'{p.proc.returncode}):\n{p.output()[-4000:]}{stacks(p)}'
                   for p in running if took.get(p, 0.0) > slow]
        # A node whose stop its own bound ended says so ('teardown: ...'), however soon.
        reports += [f'{p.name} stopped in {took[p]:.1f} s by its own bound on the stop (exit '
                    f'{p.proc.returncode}):\n{p.output()[-4000:]}'
                    for p in running if p in took and took[p] <= slow
                    and re.search(r'^teardown: ', p.output(), re.M)]
        reports += [f'{p.name} still running {grace:g} s after SIGINT, killed:\n'
                    f'{p.output()[-4000:]}{stacks(p)}' for p in stuck]
        for proc in self.procs:
            proc.close()
        return reports


def native_stacks(pid: int, timeout: float = 10.0, frames: int = 25) -> str:
    """
    Return every thread's native stack in process ``pid``, as gdb prints them in short.

    A node stuck with the GIL held prints no Python stack; gdb's shows where in C. Each
    frame keeps its function and library, not its arguments. Without gdb, or where it
    cannot attach, the reason is returned instead.
    """
    try:
        out = subprocess.run(['gdb', '-p', str(pid), '-batch', '-nx', '-ex',
                              'set print frame-arguments none', '-ex',
                              f'thread apply all bt {frames}'],
                             capture_output=True, text=True, timeout=timeout,
                             stdin=subprocess.DEVNULL)
    except (OSError, subprocess.TimeoutExpired) as exc:
        return f'(no native stacks: {exc})'
    keep = [_short_frame(ln) for ln in out.stdout.splitlines() if ln.startswith(('Thread ', '#'))]
    return '\n'.join(keep) if keep else f'(no native stacks: {out.stderr.strip()[-300:]})'


def _short_frame(line: str) -> str:
    """Return gdb's frame line as '#k function  (library or file:line)'."""
    m = re.match(r'(#\d+)\s+(?:0x[0-9a-f]+ in )?(.*?)(?: at (\S+)| from (\S+))?$', line)
    if not line.startswith('#') or m is None:
        return line
    function = m.group(2).split('(')[0].strip()[:120]
    where = m.group(3) or os.path.basename(m.group(4) or '')
    return f'{m.group(1)} {function}  ({where})' if where else f'{m.group(1)} {function}'


# A participant's deletion took 16 ms median and 114 ms at most over 270 node stops
# (node_main.MIDDLEWARE_GRACE); a loaded worker gets a wide margin.
CLIENT_TEARDOWN_BOUND = 20.0


class RosClient:
    """
    An rclpy node in the test process, on its own context and domain.

    Futures are spun with one executor and a bounded loop of spin_once. rclpy 7.1.5's
    spin_until_future_complete returns once its future is done, leaving that future's
    wake callbacks queued as executor tasks (about 3 a call) for every later wait to
    scan: a Simulate round trip grows from 1.3 to 8 ms over 400 calls, while
    spin_once runs them and stays at 0.3 ms (cf. ros2/rclpy#1702).
    """

    def __init__(self, domain_id: int, name: str = 'test_client'):
        import rclpy
        from rclpy.executors import SingleThreadedExecutor

        self.context = rclpy.Context()
        rclpy.init(context=self.context, domain_id=domain_id,
                   signal_handler_options=rclpy.SignalHandlerOptions.NO)
        self.node = rclpy.create_node(name, context=self.context)
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)

    def spin_until(self, predicate: Callable[[], bool], timeout: float) -> bool:
        deadline = time.monotonic() + timeout
        while not predicate():
            if time.monotonic() >= deadline:
                return False
            self.executor.spin_once(timeout_sec=0.02)
        return True

    def wait_for_service(self, client, timeout: float = 20.0) -> None:
        assert self.spin_until(client.service_is_ready, timeout), \
            f'service {client.srv_name} not available within {timeout} s'

    def call(self, client, request, timeout: float = 30.0):
        """
        Send ``request`` on ``client`` and wait for the answer.

        A request sent the moment a new client sees the service can go unanswered: the
        server may not have discovered the new client's reply reader yet (seen once in
        CI, on a lifecycle node's get_state: no answer in 30 s). So a client's first
        request waits ros_common.NEW_CLIENT_SETTLES s after the service shows up.
        """
        from itrs_ros.nodes.ros_common import NEW_CLIENT_SETTLES
        self.wait_for_service(client, timeout)
        settled = self.__dict__.setdefault('settled_clients', weakref.WeakSet())
        if client not in settled:
            self.spin_until(lambda: False, NEW_CLIENT_SETTLES)
            settled.add(client)
        future = client.call_async(request)
        if not self.spin_until(future.done, timeout):
            client.remove_pending_request(future)
            raise AssertionError(f'no answer from {client.srv_name} within {timeout} s')
        return future.result()

    def request(self, srv_type, name: str, request, timeout: float = 30.0):
        """Call service ``name`` through this client's one client for it (made once)."""
        clients = self.__dict__.setdefault('service_clients', {})
        client = clients.get((srv_type, name))
        if client is None:
            client = clients[(srv_type, name)] = self.node.create_client(srv_type, name)
        return self.call(client, request, timeout=timeout)

    def close(self, bound: float = CLIENT_TEARDOWN_BOUND) -> None:
        """
        Destroy the client's node and participant; end this process after ``bound`` s.

        Fast DDS's participant deletion can spin for good with the GIL held
        (Fast-DDS#6513, seen in the nodes: ``node_main``'s middleware bound), where no
        Python timer, pytest-timeout's included, gets a turn: a POSIX timer ends the
        test process then, with a message, instead of faulthandler some minutes later.
        """
        from itrs_ros.nodes.native_exit import ExitTimer
        from itrs_ros.nodes.ros_common import destroy_actions
        self.executor.shutdown()
        destroy_actions(self.node)
        sys.stdout.flush()
        sys.stderr.flush()
        timer = ExitTimer(bound, 1, f'test client: the middleware held the interpreter for '
                                    f'{bound:g} s destroying the participant; exit')
        try:
            self.node.destroy_node()
            self.context.try_shutdown()
        finally:
            timer.cancel()


def run_with_timeout(fn: Callable[[], object], timeout: float):
    """Run ``fn`` in a thread; fail the test instead of hanging if it blocks."""
    result: dict = {}

    def target():
        try:
            result['value'] = fn()
        except BaseException as exc:  # re-raised in the test thread
            result['error'] = exc

    thread = threading.Thread(target=target, daemon=True)
    thread.start()
    thread.join(timeout)
    if thread.is_alive():
        raise AssertionError(f'call did not return within {timeout} s')
    if 'error' in result:
        raise result['error']
    return result.get('value')


@contextmanager
def fresh_client(domain_id: int, name: str):
    """
    Open a client on a new DDS participant.

    After a SIGKILL, participants that saw the dead node keep listing its services until
    the lease expires, so their requests can go out before a restarted server has matched
    them, and be lost; a new participant only learns of live peers.
    """
    client = RosClient(domain_id, name=name)
    try:
        yield client
    finally:
        client.close()


@contextmanager
def spun_node(client: RosClient, name: str):
    """
    Yield a node on ``client``'s context that two threads of its own spin.

    For code that blocks its caller while other threads take the answers, as it does
    in a node's callback (the simulator client); spun as the nodes are.
    """
    import rclpy

    from itrs_ros.nodes.dispatch_executor import DispatchExecutor
    from itrs_ros.nodes.ros_common import stop_spinning
    node = rclpy.create_node(name, context=client.context)
    executor = DispatchExecutor(num_threads=2, context=client.context)
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    try:
        yield node
    finally:
        stop_spinning(executor, spinner)
        node.destroy_node()


def train_step(client: RosClient, iterations: int, timeout: float = 120.0):
    """Call itrs/train_step and return its answer."""
    from itrs_msgs.srv import TrainStep
    return client.request(TrainStep, 'itrs/train_step', TrainStep.Request(iterations=iterations),
                          timeout=timeout)


def send_goal(client: RosClient, action_type, name: str, goal, feedback: list | None = None,
              timeout: float = 60.0):
    """Send a goal to action ``name``; return its goal handle, or None if it was rejected."""
    from rclpy.action import ActionClient

    clients = client.__dict__.setdefault('action_clients', {})
    if name not in clients:
        clients[name] = ActionClient(client.node, action_type, name)
    action = clients[name]
    assert client.spin_until(action.server_is_ready, 30), f'no {name} action server'
    sent = action.send_goal_async(
        goal,
        feedback_callback=None if feedback is None else (lambda m: feedback.append(m.feedback)))
    assert client.spin_until(sent.done, timeout), f'no answer to the {name} goal'
    handle = sent.result()
    return handle if handle.accepted else None


def goal_result(client: RosClient, handle, timeout: float = 120.0):
    """Wait for a goal's end; return (status, result)."""
    result = handle.get_result_async()
    assert client.spin_until(result.done, timeout), 'no result'
    return result.result().status, result.result().result


def train_goal(client: RosClient, iterations: int, feedback: list | None = None,
               timeout: float = 60.0):
    """Send an itrs/train goal; return its goal handle, or None if it was rejected."""
    from itrs_msgs.action import Train
    return send_goal(client, Train, 'itrs/train', Train.Goal(iterations=iterations),
                     feedback, timeout)


def wait_recorded(client: RosClient, topics, timeout: float) -> dict:
    """
    Poll ``recorder/status`` until it counts a message on each of ``topics``.

    ``topics`` may map each topic to the count it must reach instead. The recorder may
    discover a publisher seconds after its messages went out; a transient-local history
    then brings them at once, so a test waits for the counts rather than a fixed time.
    """
    from std_srvs.srv import Trigger

    least = topics if isinstance(topics, dict) else dict.fromkeys(topics, 1)
    status = client.node.create_client(Trigger, 'recorder/status')
    deadline = time.monotonic() + timeout
    try:
        while True:
            answer = client.call(status, Trigger.Request())
            report = json.loads(answer.message)
            assert answer.success and not report['closed']
            missing = [t for t, n in least.items() if report['counts'].get(t, 0) < n]
            if not missing:
                return report['counts']
            assert time.monotonic() < deadline, f'too little recorded on {missing}: {report}'
            client.spin_until(lambda: False, 0.2)
    finally:
        client.node.destroy_client(status)


def tampered_spec(spec: str, field: str, change) -> str:
    """Return ``spec`` with its snapshot's ``field`` array passed through ``change``."""
    import base64

    import numpy as np
    d = json.loads(spec)
    dtype = '<i8' if field == 'ids' else '<f8'
    values = np.frombuffer(base64.b64decode(d['record'][field]), dtype=dtype).copy()
    d['record'][field] = base64.b64encode(change(values).astype(dtype).tobytes()).decode()
    return json.dumps(d)


def statuses(client, name: str) -> list:
    """Subscribe to /diagnostics; return the list its statuses called ``name`` are added to."""
    from diagnostic_msgs.msg import DiagnosticArray
    from itrs_ros.nodes.ros_common import volatile_qos
    got: list = []
    client.node.create_subscription(
        DiagnosticArray, '/diagnostics',
        lambda m: got.extend(s for s in m.status if s.name == name), volatile_qos())
    return got


def status_values(status) -> dict[str, str]:
    """Return a diagnostic status's values by key."""
    return {v.key: v.value for v in status.values}
