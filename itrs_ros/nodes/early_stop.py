"""
A stop signal that arrives while a node process is still importing ends it cleanly.

Imported first by every node module. Between the interpreter's start and
``node_main.run_node`` (rclpy, numpy and PyBullet take a second or more to import on
a loaded machine) Python's default SIGINT handler would print a ``KeyboardInterrupt``
traceback from some import and the process would die of the signal. Nothing has been
acknowledged yet, so the process leaves with exit code 0. ``run_node`` replaces this
handler with its own before it builds the node.

Only a process started as one of the package's executables (``lib/itrs_ros/<name>``)
is affected: a test or a tool that imports a node module keeps its own handlers.
"""

import os
import signal
import sys
import threading

STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def _leave(_signum, _frame) -> None:
    # SIG_IGN survives interpreter finalisation; a second signal must not kill the exit.
    for sig in STOP_SIGNALS:
        signal.signal(sig, signal.SIG_IGN)
    raise SystemExit(0)


def is_node_process(argv0: str) -> bool:
    """Tell whether ``argv0`` is one of the package's installed executables."""
    return os.path.basename(os.path.dirname(os.path.abspath(argv0))) == 'itrs_ros'


def install() -> bool:
    """Install the import-time handlers in a node process; return whether it did."""
    if threading.current_thread() is not threading.main_thread():
        return False
    if not sys.argv or not is_node_process(sys.argv[0]):
        return False
    if signal.getsignal(signal.SIGINT) not in (signal.default_int_handler, signal.SIG_IGN):
        return False
    for sig in STOP_SIGNALS:
        signal.signal(sig, _leave)
    return True


install()
