"""The one ``main`` every executable of the package uses.

It gives each node ``--help`` (listing its parameters), rclpy's own ``--ros-args``
handling (``-p name:=value``, ``--params-file``), and a clean stop on SIGINT/SIGTERM:
exit code 0 and no traceback.
"""

from __future__ import annotations

import argparse
import faulthandler
import signal
import sys
from typing import Callable, Sequence

import rclpy
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy._rclpy_pybind11 import RCLInvalidROSArgsError
from rclpy.node import Node
from rclpy.utilities import remove_ros_args


def parse_cli(prog: str, description: str, parameters: Sequence[tuple[str, object, str]],
              argv: Sequence[str]) -> argparse.Namespace:
    """Handle the non-ROS part of the command line (only ``--help`` for nodes)."""
    lines = [f'  {name} (default {default!r}): {text}' for name, default, text in parameters]
    epilog = ('ROS arguments: --ros-args [-p name:=value ...] [--params-file FILE] '
              '[-r __ns:=/namespace] [-r __node:=name]\n\nParameters:\n' + '\n'.join(lines))
    parser = argparse.ArgumentParser(prog=prog, description=description, epilog=epilog,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    return parser.parse_args(list(remove_ros_args(list(argv)))[1:])


def run_node(make_node: Callable[[], Node], *, prog: str, description: str,
             parameters: Sequence[tuple[str, object, str]] = (),
             argv: Sequence[str] | None = None,
             executor_factory: Callable[[], object] = SingleThreadedExecutor) -> int:
    """Build the node, spin it until shutdown, and exit cleanly.

    Nodes that block in a callback while waiting for other callbacks (the trainer, the
    episode driver) pass a MultiThreadedExecutor factory.
    """
    argv = list(sys.argv if argv is None else argv)
    try:
        parse_cli(prog, description, parameters, argv)
    except RCLInvalidROSArgsError as exc:
        print(f'{prog}: error: bad ROS arguments: {str(exc).splitlines()[0]}', file=sys.stderr)
        return 2
    # `kill -USR1 <pid>` prints every thread's stack: a stuck node can be diagnosed live.
    faulthandler.register(signal.SIGUSR1, all_threads=True)
    rclpy.init(args=argv)
    node = None
    executor = executor_factory()
    try:
        node = make_node()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except Exception:
        # A signal during construction shuts the context down under the node's
        # first publish or service creation: that is a stop, not a failure.
        if rclpy.ok():
            raise
    finally:
        executor.shutdown()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return 0
