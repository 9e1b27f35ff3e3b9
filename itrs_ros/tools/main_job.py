"""
Run the README's main job: learn with ITRS on the PyBullet trailer, then unload.

The policy is learned with ITRS on the PyBullet trailer; a fresh trailer is then
unloaded with it while the episode is recorded.

1. A smoke check of the middleware (a 64^3 grid and a Simulate call across two
   processes), so a broken ROS set-up fails in seconds rather than after training.
2. The graph comes up from the params file (simulator on the PyBullet trailer,
   perception, trainer, decision) as separate processes.
3. TrainStep in chunks until no leaf is unresolved or the simulation budget is spent,
   with progress: simulations used, and what Naive (every action of every state) would
   have used on the same states. The simulator's own count of its physics runs, read
   from ``sim/describe`` before and after, is printed beside the trainer's (and beside
   the evaluation's and the episode's).
4. Held-out states from trailers the trainer never saw, every action simulated (the
   oracle): the policy's accuracy and its reward as a percentage of the oracle's.
5. A fresh trailer unloaded by the decision node, recorded to a bag (mcap).
The summary is printed and written to <out>/summary.json. Each run starts afresh in
<out> (default runs/main); discovery stays on localhost.
"""

from __future__ import annotations

import argparse
import json
import os
from pathlib import Path
import shutil
import subprocess
import sys
import threading
import time

import numpy as np
import yaml

ROOT = Path(__file__).resolve().parents[2]
RESENDS = 3          # times a request lost to a restarted server is sent again


def log(text: str) -> None:
    print(f'[main {time.strftime("%H:%M:%S")}] {text}', flush=True)


def smoke_check(timeout: float = 60.0) -> dict:
    from itrs_ros.nodes.node_main import launcher_env
    env = dict(os.environ)
    env.setdefault('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    env.update(launcher_env())          # the job killed: the server stops too
    server = subprocess.Popen(['smoke_server'], env=env, stdout=subprocess.DEVNULL,
                              stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        client = subprocess.run(['smoke_client', '--ros-args', '-p', f'timeout:={timeout / 2}'],
                                env=env, capture_output=True, text=True, timeout=timeout)
        lines = client.stdout.strip().splitlines()
        result = json.loads(lines[-1]) if lines else {'error': client.stderr[-2000:]}
        result['ok'] = client.returncode == 0
        return result
    finally:
        server.terminate()
        try:
            server.wait(timeout=10)
        except subprocess.TimeoutExpired:
            server.kill()


def write_params(base: Path, out: Path, args) -> Path:
    data = yaml.safe_load(base.read_text())
    data['simulator']['ros__parameters'].update(n_boxes=args.boxes, seed=args.seed)
    trainer = data['trainer']['ros__parameters']
    trainer.update(store_path=str(out / 'itrs_store.sqlite'), policy_path=str(out / 'policy.json'),
                   budget=args.budget, seed=args.seed)
    data['decision']['ros__parameters'].update(policy_path=str(out / 'policy.json'),
                                               max_episode_steps=args.episode_steps)
    path = out / 'graph.yaml'
    path.write_text(yaml.safe_dump(data, sort_keys=False))
    return path


class Client:
    """
    This process's node: service clients and a RosSimulator for evaluation.

    A background executor spins it. Every call gives up once ``graph`` (supervised) has
    lost a node for good: a trainer that died never answers its TrainStep.
    """

    def __init__(self, actions, graph=None):
        self.graph = graph
        import rclpy
        from itrs_ros.nodes.dispatch_executor import DispatchExecutor
        from itrs_ros.nodes.simulator_client import RosSimulator
        rclpy.init(signal_handler_options=rclpy.SignalHandlerOptions.NO)
        self.node = rclpy.create_node('itrs_main_job')
        from itrs_msgs.msg import Decision
        from itrs_ros.nodes.ros_common import event_qos
        self.sim = RosSimulator(self.node, actions, timeout=600.0, retries=1,
                                give_up=self._graph_lost)
        self._decided: set[int] = set()
        self._clients: dict = {}
        self._cond = threading.Condition()
        self.node.create_subscription(Decision, 'decision/action', self._on_decision, event_qos())
        self.executor = DispatchExecutor(num_threads=3)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin, daemon=True)
        self.thread.start()

    def _on_decision(self, msg) -> None:
        with self._cond:
            self._decided.add(int(msg.state_id))
            self._cond.notify_all()

    def wait_decided(self, state_id: int, timeout: float) -> None:
        """Until the decision node has published a decision on ``state_id``."""
        with self._cond:
            if not self._cond.wait_for(lambda: int(state_id) in self._decided, timeout):
                raise TimeoutError(f'the decision node saw no Features of state {state_id} '
                                   f'within {timeout} s')

    def call(self, srv_type, name: str, request, timeout: float, again: bool = False):
        """
        Call ``name`` and wait for its answer.

        A server that restarts (a respawn) before it answers loses the request: with
        ``again`` it is sent to the new one (at most RESENDS times), else the call fails.
        """
        from itrs_ros.nodes.ros_common import answer_within, GaveUp, when_restarted
        client = self._client(srv_type, name, timeout)
        for sent in range(1 + RESENDS):
            if not client.wait_for_service(timeout_sec=min(timeout, 120.0)):
                raise TimeoutError(f'service {name} not available')
            restarted = when_restarted(self.node, client)
            try:
                return answer_within(client, request, timeout,
                                     give_up=lambda: self._graph_lost() or restarted())
            except GaveUp as exc:
                if self._graph_lost():
                    raise self.graph.died from None
                if not again or sent == RESENDS:
                    raise RuntimeError(str(exc)) from None
                log(f'{exc}: sending it again')

    def _client(self, srv_type, name: str, timeout: float):
        """
        Return this node's one client for ``name``, made at its first call.

        One client a service, not one a call: a poll (recorder/status) would otherwise
        make a new client five times a second, and a new client's first request is the
        one a server can leave unanswered (config/fastdds_profiles.xml says why), so its
        first request waits ros_common.NEW_CLIENT_SETTLES s once the service shows up.
        """
        from itrs_ros.nodes.ros_common import NEW_CLIENT_SETTLES
        client = self._clients.get((srv_type, name))
        if client is None:
            client = self._clients[(srv_type, name)] = self.node.create_client(srv_type, name)
            if client.wait_for_service(timeout_sec=min(timeout, 120.0)):
                time.sleep(NEW_CLIENT_SETTLES)
        return client

    def _graph_lost(self) -> str | None:
        died = self.graph.died if self.graph is not None else None
        return str(died) if died is not None else None

    def close(self):
        import rclpy
        from itrs_ros.nodes.ros_common import stop_spinning
        stop_spinning(self.executor, self.thread)
        self.node.destroy_node()
        rclpy.try_shutdown()


class PhysicsTally:
    """
    The simulator's own count of its physics runs, read between the job's phases.

    A check on the trainer's count that does not rest on the trainer: ``sim/describe``
    says how many actions the simulator ran. A phase in which the simulator was
    respawned (its count starts again) has no figure, and neither has a backend that
    does not count.
    """

    def __init__(self, client: Client, graph) -> None:
        self.client, self.graph = client, graph
        self._last = self._read()

    def _read(self) -> tuple[int | None, int]:
        from std_srvs.srv import Trigger
        respawns = self.graph.respawns.get('simulator', 0)
        try:
            answer = self.client.call(Trigger, 'sim/describe', Trigger.Request(), timeout=60,
                                      again=True)
        except (TimeoutError, RuntimeError) as exc:
            log(f'the simulator did not say its physics runs: {exc}')
            return None, respawns
        runs = json.loads(answer.message).get('physics_runs') if answer.success else None
        return runs, respawns

    def phase(self) -> int | None:
        """Return the runs since the last call; None where the simulator cannot say."""
        (before, respawns), self._last = self._last, self._read()
        after, respawns_now = self._last
        if before is None or after is None or respawns != respawns_now:
            return None
        return after - before


def simulator_said(counted: int | None, expected: int) -> str:
    """Say the simulator's count beside the job's own."""
    if counted is None:
        return 'the simulator has no count (restarted, or a backend without physics)'
    return f'the simulator counted {counted} physics runs' + (
        '' if counted == expected else f', not {expected}')


def train(client: Client, args, n_actions: int) -> dict:
    from itrs_msgs.srv import TrainStep
    t0 = time.monotonic()
    last = None
    while True:
        # a trainer that restarts resumes from its store: the step goes to it again
        answer = client.call(TrainStep, 'itrs/train_step',
                             TrainStep.Request(iterations=args.chunk), timeout=3600, again=True)
        if not answer.success:
            raise RuntimeError(answer.message)
        info = json.loads(answer.message)
        totals = info['totals']
        sims = totals['selection_sims'] + totals['transition_sims']
        naive = n_actions * totals['iterations']
        if answer.iterations_done:
            log(f"t={info['t']:4d} states={totals['iterations']:4d} physics runs={sims:4d} "
                f'(Naive: {naive:4d}) '
                f"rejected actions={totals['rejected_actions']:4d} "
                f"states={totals['rejected_states']:3d} leaves={answer.leaves} "
                f'unresolved={answer.unresolved_leaves} [{time.monotonic() - t0:5.0f} s]')
        last = {'totals': totals, 'simulations': sims, 'naive_simulations': naive,
                'leaves': answer.leaves,
                'unresolved_leaves': answer.unresolved_leaves, 'stopped': info['stopped'],
                'policy_path': answer.policy_path, 'seconds': time.monotonic() - t0}
        if answer.iterations_done:   # the learning curve scores each step's policy at the end
            from itrs_ros.tools.pictures import snapshot_policy
            snapshot_policy(answer.policy_path, sims)
        if info['stopped'] in ('resolved', 'budget') or answer.iterations_done == 0:
            return last


def held_out(client: Client, args, policy_path: str) -> dict:
    """Every action simulated on states of unseen trailers; the policy scored on them."""
    from itrs_ros.core.itrs import evaluate
    from itrs_ros.core.policy import Policy
    sim = client.sim
    X, R = [], []
    for k in range(args.eval_trailers):
        sim.reset(10_000 + args.seed * 100 + k)
        for _ in range(args.eval_states):
            if sim.done:
                break
            s = sim.state_id
            x = sim.observe()
            rewards = [sim.simulate(s, a, commit=False).reward
                       for a in range(len(sim.action_names))]
            X.append(x)
            R.append(rewards)
            sim.simulate(s, int(np.argmax(rewards)), commit=True)
        log(f'held-out trailer {k + 1}/{args.eval_trailers}: {len(X)} states with every '
            'action simulated')
    X, R = np.asarray(X), np.asarray(R)
    from itrs_ros.tools.pictures import save_held_out
    save_held_out(policy_path, X, R)
    policy = Policy.load(policy_path)
    ev = evaluate(lambda xs: np.array([policy.decide(x).action for x in xs]), X, R)
    constant = {name: evaluate(lambda xs, a=a: np.full(len(xs), a), X, R).reward_pct
                for a, name in enumerate(sim.action_names)}
    return {'states': int(len(X)), 'simulations': int(R.size), 'accuracy': ev.accuracy,
            'reward_pct': ev.reward_pct, 'always_reward_pct': constant}


def wait_recording(client: Client, topics: list[str], timeout: float) -> None:
    """Until ``recorder/status`` counts a message on every one of ``topics``."""
    from std_srvs.srv import Trigger
    deadline = time.monotonic() + timeout
    while True:
        status = client.call(Trigger, 'recorder/status', Trigger.Request(), timeout=30,
                             again=True)
        counts = json.loads(status.message)['counts']
        missing = [t for t in topics if not counts.get(t)]
        if not missing:
            return
        if time.monotonic() >= deadline:
            raise TimeoutError(f'the recorder received nothing on {missing} within {timeout} s')
        time.sleep(0.2)


def episode(client: Client, graph, args, out: Path) -> dict:
    from std_srvs.srv import Trigger

    from itrs_msgs.srv import Reset
    bag = out / 'episode_bag'
    graph.start('episode_recorder', ['-p', f'bag_path:={bag}'])
    graph.wait_ready(60)
    # A late-matched subscriber gets only the last few latched states (events keep 1000):
    # start once the recorder holds a message from the simulator and from perception.
    wait_recording(client, ['/sim/voxel_grid', '/perception/features'], 60)
    answer = client.call(Reset, 'sim/reset', Reset.Request(seed=20_000 + args.seed), timeout=120)
    if not answer.success:
        raise RuntimeError(answer.message)
    # The episode starts from the state the decision node saw last: make it this one.
    client.wait_decided(answer.state_id, 120)
    result = client.call(Trigger, 'decision/run_episode', Trigger.Request(), timeout=3600)
    if not result.success:
        raise RuntimeError(result.message)
    summary = json.loads(result.message)
    if summary.get('start_state_id') != answer.state_id:
        raise RuntimeError(f"the episode started from state {summary.get('start_state_id')}, "
                           f'not from the fresh trailer {answer.state_id}')
    time.sleep(1.0)    # the last decisions and grids may still be on their way to the recorder
    closed = client.call(Trigger, 'recorder/stop', Trigger.Request(), timeout=60)
    summary['bag'] = json.loads(closed.message)
    return summary


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog='itrs_main', description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--config', default=str(ROOT / 'config' / 'graph.yaml'))
    parser.add_argument('--out', default=str(ROOT / 'runs' / 'main'))
    parser.add_argument('--budget', type=int, default=600, help='training simulations at most')
    parser.add_argument('--boxes', type=int, default=150, help='boxes per trailer')
    parser.add_argument('--chunk', type=int, default=5, help='iterations per TrainStep')
    parser.add_argument('--eval-trailers', type=int, default=5)
    parser.add_argument('--eval-states', type=int, default=4, help='held-out states per trailer')
    parser.add_argument('--episode-steps', type=int, default=250,
                        help='actions at most in the unload episode')
    parser.add_argument('--seed', type=int, default=1)
    parser.add_argument('--smoke-only', action='store_true',
                        help='stop after the middleware check')
    args = parser.parse_args(argv)

    started = time.monotonic()
    log('smoke check: VoxelGrid + Simulate across two processes over DDS')
    smoke = smoke_check()
    if not smoke['ok']:
        log(f'smoke check FAILED: {smoke}')
        return 1
    log(f"smoke check passed (grid sha256 {smoke['sha256'][:12]}..., "
        f"Simulate {smoke['simulate_ms']} ms)")
    if args.smoke_only:
        return 0

    from itrs_ros.tools.bringup import Graph, NodeDied
    out = Path(args.out)
    if out.exists():
        shutil.rmtree(out)
    out.mkdir(parents=True)
    params = write_params(Path(args.config), out, args)
    actions = yaml.safe_load(params.read_text())['simulator']['ros__parameters']['actions']
    graph = Graph(params, ['simulator', 'perception', 'trainer', 'decision'],
                  log_dir=out / 'logs', echo=False)
    log(f'starting the graph {graph.nodes} (logs in {out / "logs"})')
    graph.start_all()
    graph.supervise()            # respawns what the params file lists under respawn
    client = None
    summary: dict = {'config': vars(args)}
    try:
        graph.wait_ready(180)
        client = Client(actions, graph)
        tally = PhysicsTally(client, graph)
        log(f'training with ITRS: budget {args.budget} physics runs, {args.boxes}-box '
            f'trailers, actions {actions}')
        summary['training'] = train(client, args, len(actions))
        summary['training']['simulator_counted'] = tally.phase()
        log('evaluating on held-out trailers (every action simulated: the oracle)')
        summary['held_out'] = held_out(client, args, summary['training']['policy_path'])
        summary['held_out']['simulator_counted'] = tally.phase()
        h = summary['held_out']
        always = ', '.join(f'{k} {v:.1f} %' for k, v in h['always_reward_pct'].items())
        log(f"held-out: accuracy {h['accuracy']:.3f}, reward {h['reward_pct']:.1f} % of the "
            f'oracle (always-one-action: {always})')
        log('unloading a fresh trailer with the learned policy, recording the episode')
        summary['episode'] = episode(client, graph, args, out)
        summary['episode']['simulator_counted'] = tally.phase()
        graph.check()
    except NodeDied as exc:
        log(f'ERROR: {exc}')
        return 1
    finally:
        if client is not None:
            client.close()
        codes = graph.stop()
    summary['seconds'] = time.monotonic() - started
    from itrs_ros.tools.pictures import write_run_pictures
    summary['pictures'] = write_run_pictures(out, summary)
    made = sorted(k for k in summary['pictures'] if k != 'errors')
    failed = summary['pictures']['errors']
    log(f"pictures in {out / 'pictures'}: {', '.join(made) or 'none'}"
        + (f'; not made: {failed}' if failed else ''))
    (out / 'summary.json').write_text(json.dumps(summary, indent=2))
    t, h, e = summary['training'], summary['held_out'], summary['episode']
    saved = 100.0 * (1 - t['simulations'] / max(t['naive_simulations'], 1))
    best_const = max(h['always_reward_pct'].items(), key=lambda kv: kv[1])
    gain = h['reward_pct'] - best_const[1]
    lines = [
        '',
        '==================== ITRS on the PyBullet trailer: summary ====================',
        f"training        {t['totals']['iterations']} states, {t['simulations']} physics runs, "
        'trials and commits',
        f"                (Naive on the same states: {t['naive_simulations']}, {saved:.0f} % "
        f"fewer, {100 - saved:.0f} % of Naive's);",
        f"                {simulator_said(t['simulator_counted'], t['simulations'])};",
        f"                {t['totals']['rejected_actions']} actions and "
        f"{t['totals']['rejected_states']} states rejected;",
        f"                tree {t['leaves']} leaves, {t['unresolved_leaves']} unresolved; "
        f"stopped: {t['stopped']}; {t['seconds']:.0f} s",
        f"held-out        {h['states']} states of {args.eval_trailers} unseen trailers: "
        f"accuracy {h['accuracy']:.3f},",
        f"                reward {h['reward_pct']:.1f} % of the oracle ({h['simulations']} "
        f"evaluation runs, {simulator_said(h['simulator_counted'], h['simulations'])});",
        f'                best constant action {best_const[0]} {best_const[1]:.1f} %, the '
        f'policy {gain:+.1f} points',
        f"episode         {e['steps']} actions, {e['boxes_unloaded']} boxes unloaded "
        f"({e['boxes_per_action']:.2f} per action),",
        f"                {simulator_said(e['simulator_counted'], e['steps'])},",
        f"                {e['boxes_dropped']} dropped, trailer empty: {e['trailer_empty']}, "
        f"actions {e['actions']}",
        f"                {e.get('idle_overrides', 0)} idle repeats avoided"
        + ('; stopped: no action unloaded a box' if e.get('stalled') else ''),
        f"bag             {e['bag']['bag']}  {e['bag']['counts']}",
        f"total           {summary['seconds']:.0f} s; node exit codes {codes}",
        '=' * 79,
    ]
    print('\n'.join(lines), flush=True)
    return 0 if all(c == 0 for c in codes.values()) else 1


if __name__ == '__main__':
    sys.exit(main())
