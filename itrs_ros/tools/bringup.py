"""
Bring the node graph up as separate processes from one ROS params YAML.

``ros2 launch`` is not installable here, so this is the launch file: every node
listed under ``itrs_bringup.ros__parameters.nodes`` is started as its own process
with ``--ros-args --params-file <yaml>``; their output is prefixed with the node's
name; SIGINT/SIGTERM are forwarded to every node; a node that dies while the graph
should be running stops the graph loudly (its last output is printed, exit code 1).

``itrs_bringup.ros__parameters.simulators: N`` starts a pool: the simulator in the
root namespace (the primary: it holds the episode) plus N-1 more in /sim_1 ... with the
same parameters, and tells the trainer and the recorder their namespaces (parameter
``simulators``).

``itrs_bringup.ros__parameters.lifecycle_manager: true`` starts the managed nodes
(simulators, trainer, decision) unconfigured, and a ``lifecycle_manager`` that
configures all of them and then activates them, in that order; a startup it cannot
finish stops the graph like a node that dies. The file's ``lifecycle_manager`` section
sets its other parameters.

``itrs_bringup.ros__parameters.respawn: [simulator]`` restarts a listed node that exits
while the graph runs, after ``respawn_delay`` s (default 2), at most
``respawn_max_retries`` times (default 3; negative: without limit), as launch's
``respawn`` does; a managed node comes back unconfigured, and the lifecycle manager
brings it back up. A listed node that dies once more than that stops the graph.
"""

from __future__ import annotations

import argparse
import copy
import os
from pathlib import Path
import shutil
import signal
import subprocess
import sys
import threading
import time
from typing import Sequence

from itrs_ros.nodes.node_main import launcher_env
import yaml

EXECUTABLES = {'simulator': 'simulator', 'perception': 'perception', 'trainer': 'trainer',
               'decision': 'decision', 'episode_recorder': 'episode_recorder'}


# The lifecycle nodes a lifecycle manager brings up, in bring-up order: what each calls
# comes before it. The recorder, managed too, starts itself: it records while the others
# come up, and a pause of the graph does not pause it.
MANAGED = ('simulator', 'trainer', 'decision')
# The nodes told the pool's namespaces (their parameter simulators).
TOLD_THE_POOL = ('trainer', 'episode_recorder')
MANAGER = 'lifecycle_manager'
# The recorder's status service, which the manager waits on before its startup so that
# the bag holds the bring-up's transition events.
RECORDER_STATUS = 'recorder/status'
STARTUP_FAILED = 'startup failed'       # the manager's error line
PROFILES_VAR = 'FASTRTPS_DEFAULT_PROFILES_FILE'


def managed_order(nodes: Sequence[str], pool: Sequence[str]) -> list[str]:
    """
    Return the full names of the managed nodes among ``nodes``, in bring-up order.

    The pool's simulators (namespaces ``pool``) come right after the primary.
    """
    names = []
    for name in MANAGED:
        if name in nodes:
            names.append(f'/{name}')
            if name == 'simulator':
                names += [f'{ns}/simulator' for ns in pool]
    return names


def manager_params(nodes: Sequence[str], pool: Sequence[str]) -> dict:
    """Return the lifecycle manager's parameters that follow from the graph's nodes."""
    params = {'node_names': managed_order(nodes, pool)}
    if 'episode_recorder' in nodes:
        params['wait_for_recorder'] = RECORDER_STATUS
    return params


def respawn_params(bringup: dict, nodes: Sequence[str]) -> tuple[set, float, int]:
    """Return (the nodes to respawn, the delay in s, the most respawns per process)."""
    names = bringup.get('respawn') or []
    if not isinstance(names, list) or not all(isinstance(n, str) for n in names):
        raise ValueError(f'itrs_bringup respawn must list node names, got {names!r}')
    absent = [n for n in names if n not in nodes]
    if absent:
        raise ValueError(f'itrs_bringup respawn names {absent}, which the graph does not '
                         f'start (its nodes: {list(nodes)})')
    delay = bringup.get('respawn_delay', 2.0)
    if isinstance(delay, bool) or not isinstance(delay, (int, float)) or delay < 0:
        raise ValueError(f'itrs_bringup respawn_delay must be a number >= 0, got {delay!r}')
    retries = bringup.get('respawn_max_retries', 3)
    if isinstance(retries, bool) or not isinstance(retries, int):
        raise ValueError('itrs_bringup respawn_max_retries must be an integer (negative: no '
                         f'limit), got {retries!r}')
    return set(names), float(delay), retries


def profiles_env(environ=None) -> dict[str, str]:
    """
    Return the environment that gives a node the project's Fast DDS profiles.

    config/fastdds_profiles.xml (installed to share/itrs_ros/config) lets a service
    wait for a new caller's reply reader before it answers (the file says why). Empty
    when the environment names a profiles file already, or the file is not found.
    """
    environ = os.environ if environ is None else environ
    if environ.get(PROFILES_VAR):
        return {}
    candidates = [Path(__file__).resolve().parents[2] / 'config' / 'fastdds_profiles.xml']
    try:
        from ament_index_python.packages import get_package_share_directory
        candidates.insert(0, Path(get_package_share_directory('itrs_ros')) / 'config'
                          / 'fastdds_profiles.xml')
    except (ImportError, LookupError, OSError, ValueError):
        pass
    found = next((c for c in candidates if c.is_file()), None)
    return {PROFILES_VAR: str(found)} if found else {}


class NodeDied(RuntimeError):
    pass


def bringup_params(params_file: str | Path) -> dict:
    data = yaml.safe_load(Path(params_file).read_text()) or {}
    return (data.get('itrs_bringup') or {}).get('ros__parameters') or {}


def nodes_of(params_file: str | Path) -> list[str]:
    data = yaml.safe_load(Path(params_file).read_text()) or {}
    listed = bringup_params(params_file).get('nodes')
    nodes = list(listed) if listed else [n for n in EXECUTABLES if n in data]
    unknown = [n for n in nodes if n not in EXECUTABLES]
    if unknown:
        raise ValueError(
            f'unknown nodes {unknown} in {params_file}: known are {list(EXECUTABLES)}')
    return nodes


def executable(name: str) -> str:
    found = shutil.which(EXECUTABLES.get(name, name))
    if found is None:
        raise FileNotFoundError(f'executable {name!r} not on PATH (source scripts/env.sh)')
    return found


class Graph:
    """The running node processes of one bring-up."""

    def __init__(self, params_file: str | Path, nodes: Sequence[str] | None = None,
                 extra_args: Sequence[str] = (), log_dir: str | Path | None = None,
                 echo: bool = True):
        self.params_file = str(Path(params_file).resolve())
        self.nodes = list(nodes) if nodes else nodes_of(params_file)
        self.extra_args = list(extra_args)
        self.log_dir = Path(log_dir) if log_dir else None
        if self.log_dir:
            self.log_dir.mkdir(parents=True, exist_ok=True)
        self.echo = echo
        self.procs: dict[str, subprocess.Popen] = {}
        self.tails: dict[str, list[str]] = {}
        self.stopping = False
        self._ready: dict[str, threading.Event] = {}
        n = bringup_params(self.params_file).get('simulators', 1)
        if not isinstance(n, int) or n < 1:
            raise ValueError(f'itrs_bringup simulators must be an integer >= 1, got {n!r}')
        self.pool = [f'/sim_{i}' for i in range(1, n)]
        manage = bringup_params(self.params_file).get('lifecycle_manager', False)
        if not isinstance(manage, bool):
            raise ValueError(f'itrs_bringup lifecycle_manager must be true or false, got '
                             f'{manage!r}')
        self.manage = manage and any(name in MANAGED for name in self.nodes)
        self.respawn, self.respawn_delay, self.respawn_max_retries = respawn_params(
            bringup_params(self.params_file), self.nodes)
        self.respawns: dict[str, int] = {}
        self._starts: dict[str, tuple] = {}       # label -> the arguments of its start
        self._due: dict[str, float] = {}          # label -> when its respawn starts it
        self._checking = threading.Lock()
        self.died: NodeDied | None = None         # what supervise's thread found
        self.failure: str | None = None

    def start(self, name: str, overrides: Sequence[str] = (), label: str | None = None,
              params_file: str | None = None) -> subprocess.Popen:
        label = label or name
        self._starts[label] = (name, tuple(overrides), params_file)
        if self.manage and name in MANAGED:
            overrides = [*overrides, '-p', 'autostart:=false']
        cmd = [executable(name), '--ros-args', '--params-file',
               params_file or self.params_file, *self.extra_args, *overrides]
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
                                stdin=subprocess.DEVNULL, start_new_session=True,
                                env={**os.environ, **profiles_env(), **launcher_env()})
        self.procs[label] = proc
        self.tails[label] = []
        self._ready[label] = threading.Event()
        threading.Thread(target=self._pump, args=(label, proc), daemon=True).start()
        return proc

    def _pool_params(self) -> str:
        """
        Write the params file with the simulator's section under /**/simulator.

        A bare key applies to the root namespace only.
        """
        data = yaml.safe_load(Path(self.params_file).read_text()) or {}
        # A copy, not the same object: yaml.safe_dump would write an alias.
        data['/**/simulator'] = copy.deepcopy(data.get('simulator') or {'ros__parameters': {}})
        out = (self.log_dir or Path(self.params_file).parent) / '.pool_params.yaml'
        out.write_text(yaml.safe_dump(data, sort_keys=False))
        return str(out)

    def start_all(self) -> None:
        for name in self.nodes:
            if name in TOLD_THE_POOL and self.pool:
                self.start(name, ['-p', f'simulators:=[{", ".join(self.pool)}]'])
            else:
                self.start(name)
            if name == 'simulator' and self.pool:
                pool_params = self._pool_params()
                for ns in self.pool:
                    self.start('simulator', ['-r', f'__ns:={ns}'],
                               label=f'simulator{ns.replace("/", "_")}',
                               params_file=pool_params)
        if self.manage:
            overrides = []
            for key, value in manager_params(self.nodes, self.pool).items():
                text = f'[{", ".join(value)}]' if isinstance(value, list) else value
                overrides += ['-p', f'{key}:={text}']
            self.start(MANAGER, overrides)

    def _pump(self, name: str, proc: subprocess.Popen) -> None:
        log = open(self.log_dir / f'{name}.log', 'a') if self.log_dir else None
        for line in proc.stdout:
            tail = self.tails[name]
            tail.append(line)
            del tail[:-40]
            if 'ready' in line:
                self._ready[name].set()
            if name == MANAGER and STARTUP_FAILED in line:
                self.failure = line.strip()
            if log:
                log.write(line)
                log.flush()
            if self.echo:
                sys.stdout.write(f'[{name}] {line}')
                sys.stdout.flush()
        if log:
            log.close()

    def wait_ready(self, timeout: float = 120.0) -> None:
        deadline = time.monotonic() + timeout
        for name in list(self.procs):
            while not self._ready[name].wait(0.1):
                self.check()
                if time.monotonic() > deadline:
                    raise TimeoutError(
                        f'{name} not ready within {timeout} s:\n{"".join(self.tails[name])}')

    def supervise(self, period: float = 0.2) -> None:
        """
        Check the graph every ``period`` s from a thread of its own (respawns included).

        For a caller that blocks in long service calls (the main job): what the thread
        finds is raised by the caller's next ``check``.
        """
        def loop() -> None:
            while not self.stopping and self.died is None:
                try:
                    self.check()
                except NodeDied as exc:
                    self.died = exc
                time.sleep(period)
        threading.Thread(target=loop, name='itrs_bringup_supervise', daemon=True).start()

    def check(self) -> None:
        """Raise NodeDied if any node exited while the graph should be running."""
        with self._checking:
            self._check()

    def _check(self) -> None:
        if self.died is not None:
            raise self.died
        if self.stopping:
            return
        if self.failure:
            raise NodeDied(f'the lifecycle manager could not bring the graph up: {self.failure}')
        now = time.monotonic()
        for label, proc in list(self.procs.items()):
            if proc.poll() is None or label in self._due:
                continue
            name = self._starts[label][0]
            done = self.respawns.get(label, 0)
            if name in self.respawn and (self.respawn_max_retries < 0
                                         or done < self.respawn_max_retries):
                self.respawns[label] = done + 1
                self._due[label] = now + self.respawn_delay
                count = (f'{done + 1} of {self.respawn_max_retries}'
                         if self.respawn_max_retries >= 0 else f'{done + 1}, no limit')
                print(f'[itrs_bringup] {label} exited with code {proc.returncode}: respawning '
                      f'it in {self.respawn_delay:g} s ({count}); its last output:\n'
                      + ''.join(self.tails[label][-10:]), file=sys.stderr, flush=True)
                continue
            raise NodeDied(
                f'node {label} exited with code {proc.returncode}'
                + (f' after its last respawn ({done} of {self.respawn_max_retries})' if done
                   else '')
                + '; its last output:\n' + ''.join(self.tails[label][-20:]))
        for label, at in list(self._due.items()):
            if now >= at:
                del self._due[label]
                name, overrides, params_file = self._starts[label]
                self.start(name, overrides, label=label, params_file=params_file)

    def stop(self, sig: int = signal.SIGINT, timeout: float = 20.0) -> dict[str, int]:
        self.stopping = True
        for proc in self.procs.values():
            if proc.poll() is None:
                proc.send_signal(sig)
        codes = {}
        deadline = time.monotonic() + timeout
        for name, proc in self.procs.items():
            try:
                codes[name] = proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                # Ask for its stacks (node_main registers SIGUSR1) so the log shows why.
                proc.send_signal(signal.SIGUSR1)
                time.sleep(1.0)
                print(f'[itrs_bringup] {name} did not stop within {timeout} s: killed; its last '
                      'output:\n' + ''.join(self.tails[name][-40:]), file=sys.stderr, flush=True)
                os.killpg(proc.pid, signal.SIGKILL)
                codes[name] = proc.wait(timeout=10)
        return codes


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog='itrs_bringup', description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('params_file', help='ROS params YAML (see config/graph.yaml)')
    parser.add_argument('--nodes', nargs='*',
                        help="subset to start (default: the file's list); of "
                             f'{list(EXECUTABLES)}')
    parser.add_argument('--log-dir', help="also write each node's output to DIR/<node>.log")
    args = parser.parse_args(argv)
    try:
        graph = Graph(args.params_file, args.nodes, log_dir=args.log_dir)
        for name in graph.nodes + ([MANAGER] if graph.manage else []):
            executable(name)
    except (ValueError, OSError, yaml.YAMLError) as exc:
        print(f'[itrs_bringup] ERROR: {exc}', file=sys.stderr, flush=True)
        return 2
    received = []

    def forward(signum, _frame):
        received.append(signum)

    signal.signal(signal.SIGINT, forward)
    signal.signal(signal.SIGTERM, forward)
    graph.start_all()
    try:
        while not received:
            graph.check()
            time.sleep(0.2)
    except NodeDied as exc:
        print(f'[itrs_bringup] ERROR: {exc}', file=sys.stderr, flush=True)
        graph.stop(signal.SIGTERM)
        return 1
    codes = graph.stop(received[0])
    bad = {n: c for n, c in codes.items() if c != 0}
    if bad:
        print(f'[itrs_bringup] nodes exited uncleanly: {bad}', file=sys.stderr, flush=True)
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())
