"""
Action servers whose goals end cleanly, also when the node stops under them.

A goal's execute callback runs as an executor task. A stop signal shuts the context
down while it runs: from then on a feedback, a topic or the goal's final state can no
longer be published, and no client would hear it. Such publishes are dropped here
instead of failing the goal's work, and a goal ended by the stop is aborted.
"""

from __future__ import annotations

from typing import Callable

from rclpy.action import ActionServer, CancelResponse, GoalResponse
from rclpy.callback_groups import MutuallyExclusiveCallbackGroup
from rclpy.node import Node


def goal_server(node: Node, action_type, name: str, execute: Callable,
                refuse: Callable[[object], str | None]) -> ActionServer:
    """
    Serve ``name``: ``refuse(goal)`` gives the reason to reject a goal, or None.

    The reason is logged; any goal may be cancelled, and ``execute`` checks between its
    steps whether it was.
    """
    def on_goal(goal) -> GoalResponse:
        reason = refuse(goal)
        if reason is None:
            return GoalResponse.ACCEPT
        node.get_logger().warning(f'{action_type.__name__} goal rejected: {reason}')
        return GoalResponse.REJECT

    return ActionServer(node, action_type, name, execute_callback=execute,
                        goal_callback=on_goal,
                        cancel_callback=lambda _request: CancelResponse.ACCEPT,
                        callback_group=MutuallyExclusiveCallbackGroup())


def tell(node: Node, publish: Callable[[], None]) -> bool:
    """Publish (a feedback, a topic, a goal's state); False if the node is stopping."""
    try:
        publish()
    except RuntimeError:         # rclpy's RCLError: the stop shut the context down
        if node.context.ok():
            raise
        return False
    return True


def end_goal(node: Node, goal_handle, how: str) -> None:
    """End a goal as ``how`` says ('succeeded', 'cancelled' or 'failed')."""
    if not node.context.ok():
        end = goal_handle.abort              # the node is stopping (no client hears it)
    else:
        end = {'cancelled': goal_handle.canceled,
               'failed': goal_handle.abort}.get(how, goal_handle.succeed)
    tell(node, end)
