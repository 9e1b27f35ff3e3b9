"""
A stand-in for a managed node, one that can change its state without a transition event.

The lifecycle manager must tell a node that restarted (a new process, unconfigured
without a transition) from a transition whose events are late or lost (the same
process). A real node's events cannot be held back on purpose, so this node serves the
three interfaces the manager uses, ``get_state``, ``change_state`` and
``transition_event``, and on ``~/drop_silently`` (std_srvs/Trigger) goes unconfigured
without an event. It logs every change_state it is sent.

Run: ``python lifecycle_stand_in.py NAME`` with the ROS environment of the test.
"""

import sys

from lifecycle_msgs.msg import State, TransitionEvent
from lifecycle_msgs.srv import ChangeState, GetState
import rclpy
from rclpy.executors import ExternalShutdownException
from rclpy.node import Node
from std_srvs.srv import Trigger

PRIMARY = {'unconfigured': State.PRIMARY_STATE_UNCONFIGURED,
           'inactive': State.PRIMARY_STATE_INACTIVE, 'active': State.PRIMARY_STATE_ACTIVE}
# transition label -> (state it starts from, the transition state, the state it leads to)
TRANSITIONS = {
    'configure': ('unconfigured', (State.TRANSITION_STATE_CONFIGURING, 'configuring'),
                  'inactive'),
    'activate': ('inactive', (State.TRANSITION_STATE_ACTIVATING, 'activating'), 'active'),
    'deactivate': ('active', (State.TRANSITION_STATE_DEACTIVATING, 'deactivating'), 'inactive'),
    'cleanup': ('inactive', (State.TRANSITION_STATE_CLEANINGUP, 'cleaningup'), 'unconfigured'),
}


class StandIn(Node):

    def __init__(self, name: str):
        super().__init__(name)
        self.state = 'unconfigured'
        self.events = self.create_publisher(TransitionEvent, '~/transition_event', 10)
        self.create_service(GetState, '~/get_state', self.on_get_state)
        self.create_service(ChangeState, '~/change_state', self.on_change_state)
        self.create_service(Trigger, '~/drop_silently', self.on_drop_silently)
        self.get_logger().info(f'{self.get_name()}: {self.state}')

    def on_get_state(self, request, response):
        response.current_state = State(id=PRIMARY[self.state], label=self.state)
        return response

    def on_change_state(self, request, response):
        label = request.transition.label
        self.get_logger().info(f'change_state {label} while {self.state}')
        start, (middle, middle_label), goal = TRANSITIONS.get(label, (None, (0, ''), None))
        response.success = start == self.state
        if response.success:
            self.state = goal
            self.events.publish(TransitionEvent(
                start_state=State(id=middle, label=middle_label),
                goal_state=State(id=PRIMARY[goal], label=goal)))
        return response

    def on_drop_silently(self, request, response):
        self.state = 'unconfigured'
        response.success = True
        return response


def main() -> None:
    rclpy.init()
    node = StandIn(sys.argv[1])
    try:
        rclpy.spin(node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        node.destroy_node()
        rclpy.try_shutdown()


if __name__ == '__main__':
    main()
