"""The executor of the nodes that wait inside a callback (trainer, decision node)."""

import pytest

pytestmark = pytest.mark.ros


def test_a_callback_waiting_on_simulate_answers_hands_each_answer_on_once(procs, domain_id):
    """
    The trainer's calls from inside a callback, against a real simulator process.

    rclpy 7.1's MultiThreadedExecutor hands a task that waits in its pool's queue on
    again and again (about a thousand handlers per answer here, bench.executor_dispatch);
    DispatchExecutor hands on what is ready: an answer, a Features message, the
    callback itself.
    """
    from bench.executor_dispatch import executors, measure

    procs.start(['simulator', '--ros-args', '-p', 'backend:=synthetic'],
                name='sim').wait_for('ready', 60)
    result = measure(executors()['DispatchExecutor'], steps=20, timeout=120.0,
                     domain_id=domain_id)
    calls = len(result['calls'])
    assert calls == 20 * 4
    assert result['submissions'] <= 6 * calls, result['submissions']


def test_an_exception_in_a_callback_is_raised_from_spin(domain_id):
    import rclpy
    from rclpy.context import Context

    from itrs_ros.nodes.dispatch_executor import DispatchExecutor

    context = Context()
    rclpy.init(context=context, domain_id=domain_id,
               signal_handler_options=rclpy.SignalHandlerOptions.NO)
    try:
        node = rclpy.create_node('raises', context=context)
        executor = DispatchExecutor(2, context=context)
        executor.add_node(node)

        def fail():
            raise ValueError('from the timer')

        node.create_timer(0.01, fail)
        with pytest.raises(ValueError, match='from the timer'):
            for _ in range(200):
                executor.spin_once(timeout_sec=0.05)
        executor.shutdown(timeout_sec=5.0)
        node.destroy_node()
    finally:
        rclpy.shutdown(context=context)


@pytest.mark.parametrize('executor_name', ['MultiThreadedExecutor', 'DispatchExecutor'])
def test_stop_spinning_ends_the_spinner_before_the_node_is_destroyed(domain_id, executor_name):
    """Executor.shutdown (rclpy 7.1.6) returns while its spinner still holds the node."""
    import gc
    import threading
    import time

    import rclpy
    from rclpy.context import Context
    from rclpy.executors import MultiThreadedExecutor

    from itrs_ros.nodes.dispatch_executor import DispatchExecutor
    from itrs_ros.nodes.ros_common import stop_spinning
    from std_srvs.srv import Trigger

    make = {'MultiThreadedExecutor': MultiThreadedExecutor,
            'DispatchExecutor': DispatchExecutor}[executor_name]
    context = Context()
    rclpy.init(context=context, domain_id=domain_id,
               signal_handler_options=rclpy.SignalHandlerOptions.NO)
    try:
        node = rclpy.create_node('spun', context=context)
        node.create_service(Trigger, 'spun/status', lambda req, res: res)
        node.create_timer(0.01, lambda: None)
        executor = make(num_threads=2, context=context)
        executor.add_node(node)
        spinner = threading.Thread(target=executor.spin, daemon=True)
        spinner.start()
        time.sleep(0.3)                          # inside its wait, holding the handles
        t0 = time.monotonic()
        assert stop_spinning(executor, spinner, timeout=10.0)
        assert not spinner.is_alive() and time.monotonic() - t0 < 5.0
        node.destroy_node()                      # now, in this thread: nothing is deferred
    finally:
        context.try_shutdown()
        gc.collect()                 # its tasks (rclpy's executor's failed ones) go now


@pytest.mark.filterwarnings('ignore:MultiThreadedExecutor is used with a single thread')
def test_stop_spinning_lets_handed_on_callbacks_end_before_the_guard_goes(domain_id, capfd):
    """
    A callback queued in the pool at the stop runs against a live guard condition.

    One worker is busy in a slow timer callback while the other timer's handler waits
    in the pool's queue. rclpy 7.1.6's shutdown destroyed the guard at once; the queued
    handler then ended in InvalidHandle, printed when its task was collected ("The
    following exception was never retrieved").
    """
    import gc
    import threading
    import time

    import rclpy
    from rclpy.callback_groups import ReentrantCallbackGroup
    from rclpy.context import Context

    from itrs_ros.nodes.dispatch_executor import DispatchExecutor
    from itrs_ros.nodes.ros_common import stop_spinning

    # What earlier tests left for the collector is not this test's: rclpy's own
    # MultiThreadedExecutor, stopped above, leaves handlers that ended in InvalidHandle,
    # and one collected in this test's gc.collect() was once printed here.
    gc.collect()
    capfd.readouterr()
    context = Context()
    rclpy.init(context=context, domain_id=domain_id,
               signal_handler_options=rclpy.SignalHandlerOptions.NO)
    try:
        node = rclpy.create_node('queued', context=context)
        group = ReentrantCallbackGroup()
        busy, slow_ended = threading.Event(), threading.Event()

        def slow():
            busy.set()
            time.sleep(0.5)
            slow_ended.set()

        node.create_timer(0.01, slow, callback_group=group)
        node.create_timer(0.01, lambda: None, callback_group=group)
        executor = DispatchExecutor(1, context=context)    # the next handler queues
        executor.add_node(node)
        spinner = threading.Thread(target=executor.spin, daemon=True)
        spinner.start()
        assert busy.wait(10)
        time.sleep(0.1)
        assert stop_spinning(executor, spinner, timeout=10.0)
        assert slow_ended.is_set()                 # the stop waited for the callback
        time.sleep(0.3)
        node.destroy_node()
        del executor
        gc.collect()
        err = capfd.readouterr().err
        assert 'never retrieved' not in err and 'never awaited' not in err, err
    finally:
        context.try_shutdown()
