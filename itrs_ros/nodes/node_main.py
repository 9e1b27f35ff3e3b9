"""
The one ``main`` every executable of the package uses.

It gives each node ``--help`` (listing its parameters), rclpy's own ``--ros-args``
handling (``-p name:=value``, ``--params-file``), and a clean stop on SIGINT/SIGTERM:
exit code 0 and no traceback, however many signals arrive and whenever they arrive
(while the node is built, while it spins, while it is torn down). A node started by
itrs_bringup or the launch file stops the same way when its launcher is gone.
"""

from __future__ import annotations

import argparse
import contextlib
import faulthandler
import os
import signal
import sys
import threading
import time
from typing import Callable, Sequence

from itrs_ros.nodes.native_exit import ExitTimer
from itrs_ros.nodes.ros_common import destroy_actions, QOS_OVERRIDE_HELP
import rclpy
from rclpy._rclpy_pybind11 import RCLInvalidROSArgsError, UnknownROSArgsError
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.utilities import remove_ros_args

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)
# Callbacks still running when the stop comes (a TrainStep storing its last outcome)
# get this long to finish before the node is destroyed under them.
CALLBACK_GRACE = 20.0
# Longest a stop request can wait for the executor's wait set to return.
SPIN_WAKE = 0.25
# A stop Python dropped (StopSignals._unraisable) is signalled again after this long.
REDELIVER_AFTER = 0.05
# Longest the node's own release (store, bag, world) may take.
DESTROY_GRACE = 10.0
# How much later than DESTROY_GRACE the GIL-free watchdog ends a teardown the timer
# could not end.
UNBOUND_MARGIN = 5.0
# Longest the middleware's part (destroying the node, rclpy's shutdown) may take, and
# the GIL-free timer's margin on it. It took 16 ms (median) and 114 ms at most over 270
# stops of a full suite run on two loaded cores. Past that it is the hang seen about once
# in 500 stops: rmw_fastrtps deletes the participant (in rcl_node_fini, the GIL held)
# by first taking its listener away, and Fast DDS 2.14 waits for a discovery callback in
# flight by polling a deadline that overflows (eProsima/Fast-DDS#6513), holding the lock
# that the callback's thread needs to finish (native stacks of one such stop); it was
# not seen to end by itself in 15-20 s. By then the node has released what it holds.
MIDDLEWARE_GRACE = 2.0
MIDDLEWARE_MARGIN = 1.0
# Set by itrs_bringup and the launch file to the launcher's pid: a node whose launcher is
# gone (killed with SIGKILL, by the OOM killer) stops as on SIGINT instead of serving on
# beside the next bring-up's nodes. The launcher is watched by its pid and start time,
# polled: a launch prefix (gdb, valgrind) may stand between it and the node, and the
# kernel's parent-death signal follows the thread that started the child, which a
# respawn from a launcher's supervising thread would get when that thread ends.
PARENT_PID_VAR = 'ITRS_PARENT_PID'


def parse_cli(prog: str, description: str, parameters: Sequence[tuple[str, object, str]],
              argv: Sequence[str]) -> argparse.Namespace:
    """Handle the non-ROS part of the command line (only ``--help`` for nodes)."""
    lines = [f'  {name} (default {default!r}): {text}' for name, default, text in parameters]
    epilog = ('ROS arguments: --ros-args [-p name:=value ...] [--params-file FILE] '
              '[-r __ns:=/namespace] [-r __node:=name]\n\nParameters:\n' + '\n'.join(lines)
              + f'\n\n{QOS_OVERRIDE_HELP}')
    parser = argparse.ArgumentParser(prog=prog, description=description, epilog=epilog,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    return parser.parse_args(list(remove_ros_args(list(argv)))[1:])


class StopSignals:
    """
    Turn SIGINT/SIGTERM into one stop request; ignore every later one.

    rclpy's own handler shuts the context down and then calls the handler that was in
    place before ``rclpy.init``: this one. Python's default SIGINT handler would raise
    ``KeyboardInterrupt`` on every signal, so a second Ctrl-C (or ``timeout -s INT``
    plus launch forwarding its own) lands in the middle of ``destroy_node``.
    """

    def __init__(self):
        self.stopping = False
        self.building = True
        self.received: list[int] = []
        self._previous = {}
        self._previous_hook = None
        self._lost = False

    def install(self) -> None:
        """Replace the Python-level handlers of the stop signals (main thread only)."""
        if threading.current_thread() is not threading.main_thread():
            return
        for sig in STOP_SIGNALS:
            self._previous[sig] = signal.signal(sig, self.handle)
        self._previous_hook, sys.unraisablehook = sys.unraisablehook, self._unraisable

    def restore(self) -> None:
        """
        Put back the handlers found by ``install``, or ignore the signals after a stop.

        Python's finalisation resets the handlers it set to SIG_DFL, so a signal that
        comes while the process exits (the second of a quick pair) would kill it
        (exit -2). SIG_IGN is the one setting finalisation leaves in place.
        """
        for sig, previous in self._previous.items():
            signal.signal(sig, signal.SIG_IGN if self.received else previous)
        self._previous.clear()
        if self._previous_hook is not None:
            sys.unraisablehook, self._previous_hook = self._previous_hook, None

    def handle(self, signum, _frame) -> None:
        """Record the signal; abort a node still being built, once."""
        if self._lost:                 # the abort again, after Python dropped it
            self._lost = False
            if self.building:
                raise KeyboardInterrupt
            return
        self.received.append(signum)
        if self.stopping:
            return
        self.stopping = True
        if self.building:
            # Building can take seconds (a PyBullet trailer settling) without touching
            # the context rclpy just shut down: leave it at once.
            raise KeyboardInterrupt

    def _unraisable(self, unraisable) -> None:
        # The abort raised where Python drops exceptions (a weakref callback, such as an
        # import's module-lock one, or a __del__) would be printed with a traceback and
        # the build would go on: signal again, from a thread and a moment later, so that
        # it lands once that code has returned (a signal sent from here would land here).
        if issubclass(unraisable.exc_type, KeyboardInterrupt) and self.building and self.stopping:
            self._lost = True
            again = threading.Timer(REDELIVER_AFTER, os.kill, (os.getpid(), self.received[-1]))
            again.daemon = True
            again.start()
            return
        self._previous_hook(unraisable)

    def begin_teardown(self) -> None:
        """From here on every signal is ignored: the stop is under way."""
        self.stopping = True
        self.building = False


class NodeStopping(RuntimeError):
    """The node is shutting down: a service request in flight gets no answer."""


def fail_pending_requests(node) -> int:
    """
    Fail every service request of ``node`` still waiting for an answer.

    Once the context is shut down no answer can arrive, so a callback that waits for
    one (the trainer's Simulate calls, with timeouts of minutes) would hold the stop.
    The future completes with ``NodeStopping``: the waiting callback raises it where
    it reads the answer, which ends a TrainStep the way any simulator failure does
    (what was stored stays stored). ``Future.cancel`` would not do: a cancelled
    future never reports ``done()``.
    """
    failed = 0
    for client in list(getattr(node, 'clients', ())):
        pending = getattr(client, '_pending_requests', {})
        for future in list(pending.values()):
            if not future.done():
                future.set_exception(NodeStopping(f'{client.srv_name}: the node is stopping'))
                failed += 1
    return failed


def _tasks_executing(executor) -> bool:
    tasks = getattr(executor, '_tasks', ())
    return any(task.executing() for task, *_ in list(tasks))


def wait_for_callbacks(executor, node, timeout: float) -> bool:
    """
    Wait until the executor's running callbacks have returned.

    ``Executor.shutdown`` in rclpy 7.1.6 does not wait for them, so a node's
    ``destroy_node`` (closing the trainer's store) would run under a callback that
    is still writing. Requests the callbacks make meanwhile fail as they come. The
    executor's work tracker counts callbacks of entities only; an action goal's execute
    callback runs as a task, and destroying its server under it crashes the process, so
    executing tasks are waited for too.
    """
    tracker = getattr(executor, '_work_tracker', None)
    if tracker is None:
        return True
    deadline = time.monotonic() + timeout
    while True:
        if node is not None:
            fail_pending_requests(node)
            # A callback waiting for a message (Features, with a timeout of a minute)
            # would hold the stop as long: the node ends such waits with NodeStopping.
            abort = getattr(node, 'abort_waits', None)
            if abort is not None:
                abort()
        if tracker.wait(0.05) and not _tasks_executing(executor):
            return True
        if time.monotonic() > deadline:
            return False


def run_node(make_node: Callable[[], Node], *, prog: str, description: str,
             parameters: Sequence[tuple[str, object, str]] = (),
             argv: Sequence[str] | None = None,
             executor_factory: Callable[[], object] = SingleThreadedExecutor) -> int:
    """
    Build the node, spin it until shutdown, and exit cleanly.

    Nodes that block in a callback while waiting for other callbacks (the trainer, the
    episode driver) pass a multi-threaded executor factory (``DispatchExecutor``).
    """
    argv = list(sys.argv if argv is None else argv)
    node = None
    executor = None
    code = 0
    started = False
    stop = StopSignals()
    stop.install()
    launcher = ParentWatch()        # its start time read now: a build can take seconds
    # From here on a stop signal raises KeyboardInterrupt (once) wherever the process is,
    # reading its command line included: every step below sits inside the handlers.
    try:
        try:
            # `kill -USR1 <pid>` prints every thread's stack: a stuck node can be diagnosed
            # live.
            faulthandler.register(signal.SIGUSR1, all_threads=True)
            parse_cli(prog, description, parameters, argv)
            rclpy.init(args=argv)
            started = True
            executor = executor_factory()
            node = make_node()
            executor.add_node(node)
            stop.building = False
            # Bounded waits: rclpy's own handler is meant to wake the wait set on a signal,
            # but a node was seen blocked in an unbounded wait after SIGINT (under load).
            # Returning to Python every SPIN_WAKE seconds lets this handler's stop flag end
            # the loop whatever rclpy's handler did.
            while not stop.stopping and rclpy.ok():
                executor.spin_once(timeout_sec=SPIN_WAKE)
                if launcher.gone():
                    stop_orphaned(node, launcher.parent)
                    break
        except (KeyboardInterrupt, ExternalShutdownException):
            pass
        except RCLInvalidROSArgsError as exc:
            print(f'{prog}: error: bad ROS arguments: {str(exc).splitlines()[0]}',
                  file=sys.stderr)
            code = 2
        except UnknownROSArgsError as exc:
            print(f'{prog}: error: unknown ROS arguments: {exc}', file=sys.stderr)
            code = 2
        except ValueError as exc:
            if node is not None or stop.stopping:
                raise
            # A bad parameter value: said in one line, not as a traceback.
            print(f'{prog}: error: {exc}', file=sys.stderr)
            code = 2
        except Exception:
            # A signal during construction shuts the context down under the node's
            # first publish or service creation: that is a stop, not a failure.
            if not stop.stopping and (not started or rclpy.ok()):
                raise
        finally:
            stop.begin_teardown()
            _teardown(executor, node)
    except KeyboardInterrupt:
        # A signal between the stop and begin_teardown: the teardown already ran or
        # runs again below; either way the stop is what was asked for.
        stop.begin_teardown()
        _teardown(executor, node)
    stop.restore()
    return code


def process_started(pid: int) -> int | None:
    """Return when process ``pid`` started (clock ticks after boot); None if it is gone."""
    try:
        with open(f'/proc/{pid}/stat') as f:
            fields = f.read().rsplit(')', 1)[1].split()
    except (OSError, IndexError):
        return None
    return None if fields[0] in ('Z', 'X') else int(fields[19])      # a zombie has ended


def launcher_env() -> dict[str, str]:
    """Return the environment entry that has the nodes this process starts watch it."""
    return {PARENT_PID_VAR: str(os.getpid())}


class ParentWatch:
    """
    Say whether the launcher named in ``PARENT_PID_VAR`` is gone.

    The variable is taken out of the environment: it names this process's launcher only.
    Without /proc nothing is watched. /proc is read at most once a ``period``: the spin
    loop asks after every callback, and a read takes about 20 us.
    """

    def __init__(self, environ=None, period: float = SPIN_WAKE):
        value = (os.environ if environ is None else environ).pop(PARENT_PID_VAR, '')
        watchable = value.strip().isdigit() and os.path.exists('/proc/self/stat')
        self.parent = int(value) if watchable else None
        self._started = process_started(self.parent) if watchable else None
        self._ended = watchable and self._started is None     # before the watch began
        self._period = period
        self._next_look = 0.0

    def gone(self) -> bool:
        now = time.monotonic()
        if self.parent is not None and not self._ended and now >= self._next_look:
            self._next_look = now + self._period
            self._ended = process_started(self.parent) != self._started
        return self._ended


def stop_orphaned(node, parent: int) -> None:
    """Say in the node's log file why it stops; its output pipe has lost its reader."""
    # A write to the launcher's pipe would raise BrokenPipeError from here on.
    with open(os.devnull, 'w') as devnull:
        for stream in (sys.stdout, sys.stderr):
            with contextlib.suppress(OSError, ValueError):
                stream.flush()
            os.dup2(devnull.fileno(), stream.fileno())
    node.get_logger().warning(
        f'its launcher (pid {parent}) is gone: stopping as on SIGINT')


def _teardown(executor, node) -> None:
    """Stop the executor, let running callbacks finish, destroy the node, shut down."""
    callbacks_ended = True
    if executor is not None:
        # No thread spins any more. The executor is shut down after the callbacks end:
        # a goal that ends completes futures, whose callbacks it still takes as tasks.
        callbacks_ended = wait_for_callbacks(executor, node, CALLBACK_GRACE)
        if not callbacks_ended and node is not None:
            node.get_logger().warning(f'callbacks still running after {CALLBACK_GRACE:.0f} s '
                                      'of shutdown')
        try:
            executor.shutdown(timeout_sec=0.0)
        except Exception:  # noqa: BLE001  (an executor half-built by an aborted start)
            pass
    with bounded_teardown(DESTROY_GRACE):
        # The node's own code first (store, bag, world), under the watchdog that prints
        # where it hangs: what is left after it is the middleware's.
        release = getattr(node, 'release_held', None)
        if release is not None:
            try:
                release()
            except Exception as exc:  # noqa: BLE001  (a release that fails still lets it go)
                print(f'release: {exc!r}', file=sys.stderr)
    with bounded_teardown(MIDDLEWARE_GRACE, middleware=True, margin=MIDDLEWARE_MARGIN):
        if node is not None:
            try:
                # An action server destroyed under its running goal crashes the process.
                if callbacks_ended:
                    destroy_actions(node)
                node.destroy_node()
            except Exception as exc:  # noqa: BLE001  (destroying twice after a late signal)
                print(f'destroy_node: {exc!r}', file=sys.stderr)
        rclpy.try_shutdown()


@contextlib.contextmanager
def bounded_teardown(grace: float, middleware: bool = False, margin: float = UNBOUND_MARGIN):
    """
    End the process if the block has not returned after ``grace`` seconds.

    Stuck inside rclpy (the middleware's teardown), the process exits 0 with a warning:
    the node's own code has released everything by then. Stuck anywhere else, every
    thread's stack is printed and it exits 1. A thread stuck in C with the GIL held (as
    Fast DDS's participant teardown was seen to be) leaves the timer no turn: faulthandler's
    own thread, which needs no GIL, then prints the stacks and exits 1, ``margin`` s
    later.

    ``middleware``: the block is the middleware's alone (the node has released what it
    holds), so wherever it is stuck the process exits 0 with a warning, with the GIL
    held too: a POSIX timer (:class:`ExitTimer`) ends it then, ``margin`` s later.
    """
    timer = threading.Timer(grace, _teardown_expired, (grace, middleware))
    timer.daemon = True
    timer.start()
    native = None
    if middleware:
        # libc's _exit leaves Python's buffers unwritten: what the node said goes out now.
        sys.stdout.flush()
        sys.stderr.flush()
        native = ExitTimer(grace + margin, 0,
                           f'teardown: the middleware held the interpreter for '
                           f'{grace + margin:g} s destroying the node, which had '
                           'released what it holds; exit')
    if native is None or not native.armed:
        faulthandler.dump_traceback_later(grace + margin, exit=True)
    try:
        yield
    finally:
        if native is not None:
            native.cancel()
        faulthandler.cancel_dump_traceback_later()
        timer.cancel()


def in_rclpy(frame) -> bool:
    """Say whether ``frame``, the innermost Python frame of a thread, is rclpy's code."""
    return frame is not None and f'{os.sep}rclpy{os.sep}' in frame.f_code.co_filename


def _teardown_expired(grace: float, middleware: bool = False) -> None:
    frame = sys._current_frames().get(threading.main_thread().ident)
    sys.stdout.flush()
    if middleware or in_rclpy(frame):
        where = frame.f_code.co_name if frame is not None else 'no Python frame'
        print(f'teardown: rclpy did not finish destroying the node within {grace:g} s '
              f'(stuck in {where}, inside the middleware); the node had '
              'released what it holds: exiting', file=sys.stderr, flush=True)
        os._exit(0)
    print(f'teardown: still running after {grace:g} s; every thread:', file=sys.stderr,
          flush=True)
    faulthandler.dump_traceback(all_threads=True)
    os._exit(1)
