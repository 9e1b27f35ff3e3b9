"""
``itrs_cli``: the graph's service calls and goals from a shell; a policy in words.

``ros2 service call`` is not installable here. Every call has a timeout (a goal's
bounds the wait for its next feedback); the exit code is 0 only when the service or
the goal answered success=true. A call whose server goes away, or is killed and
started again (a respawn), ends with exit 3 and says so, without waiting out the
timeout.

  itrs_cli train -k 10            TrainStep with 10 iterations
  itrs_cli train -k 10 --feedback the Train action: a JSON line per iteration;
                                  Ctrl-C cancels the goal after its current iteration
  itrs_cli status                 the trainer's counters (JSON)
  itrs_cli describe               the simulator: backend, actions, state, and the physics
                                  runs it has counted (JSON)
  itrs_cli reset --seed 3         a new trailer in the simulator
  itrs_cli reset-dataset          empty the trainer's store (asks for --yes)
  itrs_cli simulate --state S --action A [--commit]
  itrs_cli episode                the decision node unloads the current trailer
  itrs_cli episode --feedback     the Unload action: a JSON line per committed action;
                                  Ctrl-C cancels the episode after its current action
  itrs_cli lifecycle [--node simulator] [TRANSITION]
                                  a managed node's state and transitions (JSON); with
                                  TRANSITION (configure, activate, deactivate, cleanup,
                                  shutdown) that transition first
  itrs_cli manage COMMAND         the lifecycle manager: startup, pause, resume, reset or
                                  shutdown every managed node in order; is-active asks
                                  whether all of them are active (JSON of each state)
  itrs_cli record status          the episode recorder: its bag, each topic's count
  itrs_cli record stop            close the bag (metadata.yaml); the recorder stays up
  itrs_cli record next [--bag DIR]
                                  close the bag and record into a new one (DIR, or a
                                  new timestamped runs/episode_<time>), without a restart
  itrs_cli --namespace /sim_1 ...  the same in a namespace (a pool's second simulator)
  itrs_cli import-bag BAG --store FILE   add a bag's outcomes to a store (offline)
  itrs_cli recover-bag BAG [--out DIR]    a bag whose recorder was killed, as a new
                                  complete bag (offline)
  itrs_cli policy show [--policy FILE]   the learned tree as indented text (offline)
"""

from __future__ import annotations

import argparse
import contextlib
import json
import sys
import time

from itrs_ros.nodes.lifecycle_plan import CannotPlan, COMMANDS, plan

DEFAULT_POLICY = 'runs/main/policy.json'     # where the main job writes it
SERVER_GONE = 2.0        # s without the server before a call's or a goal's wait gives up
FEEDBACK_DRAIN = 0.3     # s a goal's feedback is still taken once its result is in


@contextlib.contextmanager
def _cli_node(namespace: str = ''):
    """
    Yield (node, executor) of a one-shot ROS client; shut it all down after.

    Relative service and action names resolve in ``namespace`` (--namespace).
    """
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    rclpy.init(signal_handler_options=rclpy.SignalHandlerOptions.NO)
    node = rclpy.create_node(f'itrs_cli_{int(time.time() * 1000) % 100000}',
                             namespace=namespace)
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    try:
        yield node, executor
    finally:
        from itrs_ros.nodes.ros_common import destroy_actions
        executor.shutdown()
        destroy_actions(node)
        node.destroy_node()
        rclpy.try_shutdown()


@contextlib.contextmanager
def _interrupts():
    """Yield a list that each SIGINT appends to, instead of raising KeyboardInterrupt."""
    import signal

    interrupted: list = []
    previous = signal.signal(signal.SIGINT, lambda *_: interrupted.append(True))
    try:
        yield interrupted
    finally:
        signal.signal(signal.SIGINT, previous)


def _call(service_type, name: str, request, timeout: float, namespace: str = ''):
    with _cli_node(namespace) as (node, executor):
        return _request(node, executor, service_type, name, request, timeout)


def _request(node, executor, service_type, name: str, request, timeout: float,
             deadline: float | None = None):
    """Call ``name`` once; ``deadline`` (default: ``timeout`` from now) ends the wait."""
    deadline = time.monotonic() + timeout if deadline is None else deadline
    from itrs_ros.nodes.ros_common import when_restarted

    client = node.create_client(service_type, name)
    while not client.service_is_ready():
        if time.monotonic() > deadline:
            raise TimeoutError(f'service {name} not available within {timeout} s')
        executor.spin_once(timeout_sec=0.05)
    restarted = when_restarted(node, client)
    future = client.call_async(request)
    heard = time.monotonic()                 # the server was last seen then
    while not future.done():
        now = time.monotonic()
        if now > deadline:
            raise TimeoutError(f'no answer from {name} within {timeout} s')
        if client.service_is_ready():
            heard = now
        elif now - heard > SERVER_GONE:
            raise TimeoutError(f'{name} went away before it answered')
        # killed and started again (a respawn): the dead one stays listed for its lease
        reason = restarted()
        if reason:
            raise TimeoutError(f'{reason}: ask again')
        executor.spin_once(timeout_sec=0.05)
    return future.result()


def _get_state(node, executor, name: str, timeout: float, deadline: float) -> str:
    """Return the managed node ``name``'s state (its label)."""
    from lifecycle_msgs.srv import GetState
    return _request(node, executor, GetState, f'{name}/get_state', GetState.Request(), timeout,
                    deadline).current_state.label


def _change_state(node, executor, name: str, label: str, timeout: float,
                  deadline: float) -> bool:
    """Send the transition ``label`` to the managed node ``name``; return whether it did it."""
    from lifecycle_msgs.msg import Transition
    from lifecycle_msgs.srv import ChangeState
    return bool(_request(node, executor, ChangeState, f'{name}/change_state',
                         ChangeState.Request(transition=Transition(label=label)), timeout,
                         deadline).success)


def _lifecycle(node_name: str, transition: str | None, timeout: float,
               namespace: str = '') -> dict:
    """
    Run ``transition`` (by label) on a managed node, then report its state.

    By label, so a transition that does not start from the node's state is answered
    success=false instead of being attempted.
    """
    from lifecycle_msgs.srv import GetAvailableTransitions

    with _cli_node(namespace) as (node, executor):
        name = node.resolve_service_name(node_name.rstrip('/'))
        deadline = time.monotonic() + timeout
        out = {'node': name, 'success': True}
        if transition:
            out['transition'] = transition
            out['success'] = _change_state(node, executor, name, transition, timeout, deadline)
        out['state'] = _get_state(node, executor, name, timeout, deadline)
        available = _request(node, executor, GetAvailableTransitions,
                             f'{name}/get_available_transitions',
                             GetAvailableTransitions.Request(), timeout, deadline)
        out['transitions'] = [t.transition.label for t in available.available_transitions]
        return out


def _goal(action_type, name: str, goal, timeout: float, namespace: str = ''):
    """
    Send a goal to action ``name``; print each feedback as a JSON line; SIGINT cancels it.

    ``timeout`` bounds each wait for the server (its start, an answer, a feedback): a
    goal that keeps reporting may run for as long as it needs. A goal silent for longer
    is cancelled. Returns the result's fields with ``status`` (SUCCEEDED, CANCELED,
    ABORTED, or REJECTED with success false).
    """
    from action_msgs.msg import GoalStatus
    from rclpy.action import ActionClient

    with _interrupts() as interrupted, _cli_node(namespace) as (node, executor):
        heard = [time.monotonic()]           # the server's last sign of life

        def on_feedback(msg) -> None:
            heard[0] = time.monotonic()
            print(json.dumps(_fields(msg.feedback)), flush=True)

        def spin_until(done, what: str, stop_on_signal: bool = False):
            gone = None
            while not done():
                if stop_on_signal and interrupted:
                    return
                if time.monotonic() > heard[0] + timeout:
                    raise TimeoutError(f'{what} within {timeout} s')
                if client.server_is_ready():
                    gone = None
                elif gone is None:
                    gone = time.monotonic()
                elif time.monotonic() - gone > SERVER_GONE:
                    raise TimeoutError(f'{what}: the action server {name} went away')
                executor.spin_once(timeout_sec=0.05)

        client = ActionClient(node, action_type, name)
        while not client.server_is_ready():
            if time.monotonic() > heard[0] + timeout:
                raise TimeoutError(f'action {name} not available within {timeout} s')
            executor.spin_once(timeout_sec=0.05)
        sent = client.send_goal_async(goal, feedback_callback=on_feedback)
        spin_until(sent.done, 'no answer to the goal')
        handle = sent.result()
        if not handle.accepted:
            return {'success': False, 'status': 'REJECTED',
                    'message': f'{name} rejected the goal (its node logs why)'}
        result = handle.get_result_async()
        try:
            spin_until(result.done, 'no feedback or result', stop_on_signal=True)
        except TimeoutError:
            handle.cancel_goal_async()       # a silent goal is not left running
            executor.spin_once(timeout_sec=0.5)
            raise
        if not result.done():
            print('itrs_cli: cancelling the goal (it ends after its current step)',
                  file=sys.stderr, flush=True)
            cancel = handle.cancel_goal_async()
            heard[0] = time.monotonic()
            spin_until(cancel.done, 'no answer to the cancel request')
            spin_until(result.done, 'no result after the cancel')
        # The feedback topic and the result service are separate DDS entities: the last
        # feedback, published before the result, can be taken after it (seen in CI: an
        # episode of 2 steps printed the feedback of step 1 only).
        drained = time.monotonic() + FEEDBACK_DRAIN
        while time.monotonic() < drained:
            executor.spin_once(timeout_sec=0.05)
        names = {v: k.removeprefix('STATUS_') for k, v in vars(GoalStatus).items()
                 if k.startswith('STATUS_')}
        status = result.result().status
        return {**_fields(result.result().result), 'status': names.get(status, str(status))}


def _fields(msg) -> dict:
    out = {}
    for name in msg.get_fields_and_field_types():
        value = getattr(msg, name)
        if name == 'message':
            try:
                value = json.loads(value)
            except (TypeError, ValueError):
                pass
        out[name] = value if isinstance(value, (int, float, str, bool, dict, list)) else str(value)
    return out


def _next_bag(recorder: str, bag: str, timeout: float, namespace: str = '') -> dict:
    """
    Close the recorder's bag and have it record into a new one, ``bag`` or timestamped.

    The recorder reads ``bag_path`` at configure and refuses it while configured, so
    this takes it down to unconfigured (which closes the bag), sets the path, and
    brings it back up.
    """
    from rcl_interfaces.msg import Parameter, ParameterType, ParameterValue
    from rcl_interfaces.srv import SetParameters
    from std_srvs.srv import Trigger

    with _cli_node(namespace) as (node, executor):
        name = node.resolve_service_name(recorder.rstrip('/'))
        deadline = time.monotonic() + timeout

        def ask(service_type, service, request):
            return _request(node, executor, service_type, service, request, timeout, deadline)

        def state() -> str:
            return _get_state(node, executor, name, timeout, deadline)

        def change(label: str) -> bool:
            return _change_state(node, executor, name, label, timeout, deadline)

        before = json.loads(ask(Trigger, 'recorder/status', Trigger.Request()).message)
        out = {'node': name, 'success': False, 'closed': before.get('bag'), 'done': []}
        try:
            down = [t for _, t in plan('reset', {name: state()}, [name])]
        except CannotPlan as exc:                  # finalized: its process must be restarted
            out['message'] = str(exc)
            return out
        for label in down:
            if not change(label):
                out['message'] = f'{label} {name} failed (its log says why); it is {state()}'
                return out
            out['done'].append(label)
        value = ParameterValue(type=ParameterType.PARAMETER_STRING, string_value=bag)
        result = ask(SetParameters, f'{name}/set_parameters', SetParameters.Request(
            parameters=[Parameter(name='bag_path', value=value)])).results[0]
        if not result.successful:
            out['message'] = f'bag_path {bag!r} refused: {result.reason}'
            return out
        for _, label in plan('startup', {name: 'unconfigured'}, [name]):
            if not change(label):
                out['message'] = (f'{label} {name} failed (its log says why: a bag directory '
                                  f'that exists already is refused); it is {state()}')
                return out
            out['done'].append(label)
        after = json.loads(ask(Trigger, 'recorder/status', Trigger.Request()).message)
        out.update(success=True, bag=after['bag'], state=after['state'])
        return out


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog='itrs_cli', description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument('--timeout', type=float, default=600.0,
                        help='seconds to wait for an answer (with --feedback: for the '
                             "goal's next feedback)")
    parser.add_argument('--namespace', default='',
                        help="the graph's namespace: relative service names resolve in it "
                             "(e.g. /sim_1, a pool's second simulator)")
    sub = parser.add_subparsers(dest='command', required=True)
    train = sub.add_parser('train', help='run TrainStep')
    train.add_argument('-k', '--iterations', type=int, default=1)
    train.add_argument('--feedback', action='store_true',
                       help='send a Train action goal instead: print its feedback, and '
                            'cancel it on Ctrl-C')
    sub.add_parser('status', help="the trainer's counters")
    sub.add_parser('describe', help='the simulator: backend, actions, state, its physics runs')
    reset = sub.add_parser('reset', help='new trailer in the simulator')
    reset.add_argument('--seed', type=int, default=0)
    reset.add_argument('--boxes', type=int, default=0)
    rd = sub.add_parser('reset-dataset', help="empty the trainer's store")
    rd.add_argument('--yes', action='store_true',
                    help='confirm: the stored simulations are deleted')
    sim = sub.add_parser('simulate', help='one Simulate call')
    sim.add_argument('--state', type=int, required=True)
    sim.add_argument('--action', type=int, required=True)
    sim.add_argument('--commit', action='store_true')
    episode = sub.add_parser('episode', help='the decision node unloads the current trailer')
    episode.add_argument('--feedback', action='store_true',
                         help='send an Unload action goal instead: print its feedback, and '
                              'cancel it on Ctrl-C')
    episode.add_argument('--max-steps', type=int, default=0,
                         help="with --feedback: committed actions at most (0: the node's "
                              'max_episode_steps)')
    life = sub.add_parser('lifecycle', help="a managed node's state; a transition")
    life.add_argument('transition', nargs='?',
                      choices=['configure', 'activate', 'deactivate', 'cleanup', 'shutdown'])
    life.add_argument('--node', default='simulator',
                      help='the managed node (default: simulator, in --namespace)')
    manage = sub.add_parser('manage', help='the lifecycle manager: every managed node at once')
    manage.add_argument('manage_command', metavar='COMMAND', choices=[*COMMANDS, 'is-active'],
                        help=f"one of {', '.join(COMMANDS)}, is-active")
    manage.add_argument('--manager', default='lifecycle_manager',
                        help='the lifecycle manager node (default: lifecycle_manager)')
    record = sub.add_parser('record', help='the episode recorder: status, stop, next bag')
    record.add_argument('record_command', metavar='COMMAND', choices=['status', 'stop', 'next'],
                        help='status, stop (close the bag) or next (a new bag)')
    record.add_argument('--bag', default='',
                        help="with next: the new bag's directory, which must not exist "
                             "(default: a new timestamped one in the recorder's runs/)")
    record.add_argument('--recorder', default='episode_recorder',
                        help='the recorder node (default: episode_recorder)')
    imp = sub.add_parser('import-bag', help="add a bag's outcomes to a store (no ROS needed)")
    imp.add_argument('bag')
    imp.add_argument('--store', required=True)
    rec = sub.add_parser('recover-bag', help='the messages of a bag whose recorder was killed, '
                                             'to a new complete bag (no ROS needed)')
    rec.add_argument('bag')
    rec.add_argument('--out', help='the new bag (default: BAG_recovered)')
    pol = sub.add_parser('policy', help='a policy file, offline (no ROS needed)')
    pol_sub = pol.add_subparsers(dest='policy_command', required=True)
    show = pol_sub.add_parser('show', help='print the tree as indented text')
    show.add_argument('--policy', default=DEFAULT_POLICY,
                      help=f'policy file (default {DEFAULT_POLICY})')
    args = parser.parse_args(argv)

    if args.command == 'policy':
        return _policy_show(args.policy)

    if args.command == 'recover-bag':
        from itrs_ros.tools.bag_recover import recover
        return _print_offline(recover, args.bag, args.out)

    if args.command == 'import-bag':
        from itrs_ros.tools.bag_import import import_bag
        return _print_offline(import_bag, args.bag, args.store)

    try:
        answer = _dispatch(args)
    except TimeoutError as exc:
        print(f'itrs_cli: error: {exc}', file=sys.stderr)
        return 3
    if answer is None:
        return 2
    fields = answer if isinstance(answer, dict) else _fields(answer)
    print(json.dumps(fields, indent=2))
    return 0 if fields['success'] else 1


def _print_offline(job, *args) -> int:
    """Print what an offline command returns as JSON; a bad file is one line and exit 2."""
    try:
        print(json.dumps(job(*args)))
    except (ValueError, OSError) as exc:
        print(f'itrs_cli: error: {exc}', file=sys.stderr)
        return 2
    return 0


def _policy_show(path: str) -> int:
    from itrs_ros.core.policy import Policy
    from itrs_ros.tools.policy_view import tree_text
    try:
        policy = Policy.load(path)
    except FileNotFoundError:
        print(f'itrs_cli: error: no policy file {path} (train first, or pass --policy FILE)',
              file=sys.stderr)
        return 2
    except (OSError, ValueError, KeyError) as exc:
        print(f'itrs_cli: error: cannot read policy {path}: {exc}', file=sys.stderr)
        return 2
    print(tree_text(policy))
    return 0


def _dispatch(args):
    from std_srvs.srv import Trigger

    from itrs_msgs.srv import ManageNodes, Reset, Simulate, TrainStep
    from itrs_msgs.action import Train, Unload

    def call(service_type, name, request):
        return _call(service_type, name, request, args.timeout, args.namespace)

    def goal(action_type, name, message):
        return _goal(action_type, name, message, args.timeout, args.namespace)

    if args.command == 'train' and args.feedback:
        answer = goal(Train, 'itrs/train', Train.Goal(iterations=args.iterations))
    elif args.command == 'episode' and args.feedback:
        answer = goal(Unload, 'decision/unload', Unload.Goal(max_steps=args.max_steps))
    elif args.command == 'lifecycle':
        answer = _lifecycle(args.node, args.transition, args.timeout, args.namespace)
    elif args.command == 'record' and args.record_command == 'next':
        answer = _next_bag(args.recorder, args.bag, args.timeout, args.namespace)
    elif args.command == 'record':
        answer = call(Trigger, f'recorder/{args.record_command}', Trigger.Request())
    elif args.command == 'manage' and args.manage_command == 'is-active':
        answer = call(Trigger, f'{args.manager}/is_active', Trigger.Request())
    elif args.command == 'manage':
        answer = call(ManageNodes, f'{args.manager}/manage_nodes',
                      ManageNodes.Request(command=COMMANDS.index(args.manage_command)))
    elif args.command == 'train':
        answer = call(TrainStep, 'itrs/train_step', TrainStep.Request(iterations=args.iterations))
    elif args.command == 'status':
        answer = call(Trigger, 'itrs/status', Trigger.Request())
    elif args.command == 'describe':
        answer = call(Trigger, 'sim/describe', Trigger.Request())
    elif args.command == 'reset':
        answer = call(Reset, 'sim/reset', Reset.Request(seed=args.seed, n_boxes=args.boxes))
    elif args.command == 'reset-dataset':
        if not args.yes:
            print('reset-dataset deletes every stored simulation: repeat with --yes',
                  file=sys.stderr)
            return None
        answer = call(Trigger, 'itrs/reset_dataset', Trigger.Request())
    elif args.command == 'simulate':
        answer = call(Simulate, 'sim/simulate',
                      Simulate.Request(state_id=args.state, action=args.action,
                                       commit=args.commit))
    else:
        answer = call(Trigger, 'decision/run_episode', Trigger.Request())
    return answer


if __name__ == '__main__':
    sys.exit(main())
