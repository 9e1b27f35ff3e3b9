"""
A MultiThreadedExecutor that hands each ready callback to its thread pool once.

rclpy 7.1.5's MultiThreadedExecutor (ros2/rclpy#1452, not fixed in that release) yields
a task that waits in its pool's queue as ready work again on its next pass and submits
it again, and while such a task exists its wait returns at once. The spinning thread
then loops holding the GIL, the pool's workers hardly get to start the task, and the
loop feeds itself: measured here, a trainer blocked in a TrainStep submitted about 5000
handlers a second for the few Simulate answers and Features it was sent, burned a core,
and each answer reached its waiting thread 20-400 ms late (``python -m
bench.executor_dispatch``).

This executor submits a task once and then waits, a bounded time, until a worker has
started it; the task is handed on again only when it is ready anew (a coroutine that
resumes). The spinning thread sleeps while nothing new is ready, as rclpy's own
SingleThreadedExecutor does.

Its shutdown waits, a bounded time, for the callbacks it has handed on before the guard
condition they trigger is destroyed (rclpy 7.1.6's does not wait at all).
"""

from __future__ import annotations

import threading

from rclpy.executors import (ConditionReachedException, ExternalShutdownException,
                             MultiThreadedExecutor, ShutdownException, TimeoutException)

# How long the spinning thread waits for a worker to start a task it handed on. A worker
# that is free starts it within microseconds; with every worker busy the loop wakes at
# this period instead of spinning, and hands nothing on twice.
START_WAIT = 0.05


class DispatchExecutor(MultiThreadedExecutor):
    """MultiThreadedExecutor whose spin hands each ready task to the pool once."""

    def __init__(self, num_threads: int | None = None, **kwargs):
        super().__init__(num_threads=num_threads, **kwargs)
        self._queued: dict[object, threading.Event] = {}
        self._handed = 0                      # tasks handed to the pool and not yet ended
        self._handed_changed = threading.Condition()

    def _spin_once_impl(self, timeout_sec=None, wait_condition=lambda: False) -> None:
        try:
            task, _, _ = self.wait_for_ready_callbacks(timeout_sec, None, wait_condition)
        except (ExternalShutdownException, ShutdownException, TimeoutException,
                ConditionReachedException):
            return
        started = self._queued.get(task)
        if started is None:
            started = self._queued[task] = threading.Event()
            with self._handed_changed:
                self._handed += 1
            try:
                self._executor.submit(self._start, task, started)
            except RuntimeError:            # the pool is shut down: so is the executor
                self._queued.pop(task, None)
                self._ended()
                return
            if task not in self._futures:        # a resumed coroutine is listed once
                self._futures.append(task)
        started.wait(START_WAIT)
        for done in [f for f in self._futures if f.done()]:
            self._futures.remove(done)
            done.result()           # a callback's exception is raised here, as rclpy does

    def shutdown(self, timeout_sec: float | None = None) -> bool:
        """
        Stop spinning, let the callbacks handed on end, then clean up.

        rclpy 7.1.6's ``Executor.shutdown`` sets ``_is_shutdown`` and then tests it to
        decide whether to wait, so it never waits: it destroys the guard condition that
        every handler triggers after its take while handlers still run or wait in the
        pool's queue. Such a handler ends in InvalidHandle, a task exception nobody
        retrieves ("The following exception was never retrieved" when it is collected).
        Here the pool takes no new work, what it holds runs to its end, and only then is
        the guard destroyed. Returns False, the guard kept, if callbacks still run after
        ``timeout_sec`` (None or negative: no bound, as rclpy's).
        """
        with self._shutdown_lock:
            if not self._is_shutdown:
                self._is_shutdown = True
                if self._guard is not None:
                    self._guard.trigger()       # the spinning thread's wait ends
        self._executor.shutdown(wait=False)
        bound = None if timeout_sec is None or timeout_sec < 0 else timeout_sec
        with self._handed_changed:
            if not self._handed_changed.wait_for(lambda: self._handed == 0, bound):
                return False
        return super().shutdown(timeout_sec=0.0)

    def _start(self, task, started: threading.Event) -> None:
        # Out of the queue before it runs: a coroutine that awaits and is resumed later
        # is ready anew and handed on again then.
        self._queued.pop(task, None)
        started.set()
        try:
            task()
        finally:
            self._ended()

    def _ended(self) -> None:
        with self._handed_changed:
            self._handed -= 1
            self._handed_changed.notify_all()
