"""
What the package's managed (lifecycle) nodes share.

A managed node reads its configure-time parameters at each configure transition, so
they can be set while it is unconfigured and are refused, with the reason, otherwise.
With ``autostart`` (the default) it configures and activates itself as it starts, the
way a plain node would start; ``-p autostart:=false`` leaves the transitions to a
lifecycle manager or ``ros2 lifecycle set``.
"""

from __future__ import annotations

from typing import Sequence

from itrs_ros.nodes.ros_common import declare, Param, value_of
from rcl_interfaces.msg import SetParametersResult
from rclpy._rclpy_pybind11 import RCLError
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn

AUTOSTART = Param('autostart', True, 'configure and activate at start-up (false: wait for the '
                                     'lifecycle transitions, as a lifecycle manager sends them)')


class ManagedNode(LifecycleNode):
    """
    A lifecycle node whose subclass says what configure builds and cleanup releases.

    Subclasses implement ``configure`` (raise to fail the transition; the node stays
    unconfigured), ``release`` (undo configure; also on shutdown, error and destroy),
    and may extend ``on_activate`` / ``on_deactivate``. ``active`` is true between them.
    """

    def __init__(self, name: str, configure_params: Sequence[Param],
                 fixed_params: Sequence[Param] = ()):
        super().__init__(name)
        self._guard_change_state()
        self._configure_params = list(configure_params)
        self.params = declare(self, self._configure_params, read_only=False)
        self.params.update(declare(self, [*fixed_params, AUTOSTART]))
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.configured = False
        self.active = False
        self.finalized = False
        self._configure_error: Exception | None = None
        self._autostarting = False

    def autostart(self) -> None:
        """Configure and activate if ``autostart`` (the end of a subclass's __init__)."""
        if not self.params['autostart']:
            self.get_logger().info('unconfigured: waiting for the lifecycle transitions '
                                   'configure and activate (autostart is false)')
            return
        self._autostarting = True
        if self.trigger_configure() != TransitionCallbackReturn.SUCCESS:
            # said once, by node_main: a bad parameter value exits 2 in one line
            raise self._configure_error or RuntimeError('configure failed')
        self._autostarting = False
        self.trigger_activate()

    # -- what a subclass provides ------------------------------------------------------
    # For the log and the refusals: what the node is called, what it holds back while it
    # is inactive, and how its running work ends when it is deactivated.
    role = 'node'
    holds_back = 'its work is refused'
    running_ends = ''

    def work_running(self) -> bool:
        return False

    def configure(self) -> None:
        raise NotImplementedError

    def release(self) -> None:
        raise NotImplementedError

    # -- the transitions -----------------------------------------------------------------
    def on_configure(self, state) -> TransitionCallbackReturn:
        self.params.update({p.name: value_of(self, p.name) for p in self._configure_params})
        self._configure_error = None
        try:
            self.configure()
        except Exception as exc:  # noqa: BLE001  (said; the node stays unconfigured)
            self._configure_error = exc
            if not self._autostarting:
                self.get_logger().error(f'configure failed: {exc}')
            self.release()
            return TransitionCallbackReturn.FAILURE
        self.configured = True
        return super().on_configure(state)

    def on_activate(self, state) -> TransitionCallbackReturn:
        self.active = True
        return super().on_activate(state)

    def on_deactivate(self, state) -> TransitionCallbackReturn:
        self.active = False
        note = f' ({self.running_ends})' if self.running_ends and self.work_running() else ''
        self.get_logger().info(f'inactive: {self.holds_back} until activate{note}')
        return super().on_deactivate(state)

    def refusal(self) -> str | None:
        """Return why work is refused now (the node is not active), or None."""
        if self.active:
            return None
        return f'the {self.role} is {self.lifecycle_label}: activate it first'

    def on_cleanup(self, state) -> TransitionCallbackReturn:
        self.release_held()
        self.get_logger().info('unconfigured: released')
        return super().on_cleanup(state)

    def on_shutdown(self, state) -> TransitionCallbackReturn:
        self.release_held()
        self.finalized = True
        return super().on_shutdown(state)

    def on_error(self, state) -> TransitionCallbackReturn:
        self.release_held()
        return super().on_error(state)

    def destroy_node(self):
        self.release_held()
        super().destroy_node()
        # rclpy's LifecycleNode keeps its state machine (transition_event and the
        # lifecycle services, in rcl) past destroy_node, and with it the node's handle:
        # see ros_common.destroy_actions for what that costs.
        machine = getattr(self, '_state_machine', None)
        if machine is not None:
            machine.destroy_when_not_in_use()

    def release_held(self) -> None:
        """Let go of what the node holds (store, bag, world) and stop its work; idempotent."""
        self.active = False
        if self.configured:
            self.configured = False
            self.release()

    @property
    def lifecycle_label(self) -> str:
        if self.finalized:
            return 'finalized'
        if not self.configured:
            return 'unconfigured'
        return 'active' if self.active else 'inactive'

    def _guard_change_state(self) -> None:
        # rclpy 7.1.5 raises from the change_state service when the requested transition
        # id does not start from the current state, which ends the process
        # (ros2/rclpy#1209): answer success=false instead, as rclcpp's nodes do.
        service = self._service_change_state
        change = service.callback

        def guarded(request, response):
            try:
                return change(request, response)
            except RCLError as exc:
                self.get_logger().warning(
                    f'transition {request.transition.id} {request.transition.label!r} refused '
                    f'in state {self.lifecycle_label}: {str(exc).split(",")[0]}')
                response.success = False
                return response
        service.callback = guarded

    def _on_set_parameters(self, parameters) -> SetParametersResult:
        names = {p.name for p in self._configure_params}
        changed = [q.name for q in parameters if q.name in names]
        if changed and self.lifecycle_label != 'unconfigured':
            return SetParametersResult(
                successful=False,
                reason=f'{", ".join(changed)}: read at configure, and node {self.get_name()} '
                       f'is {self.lifecycle_label}: deactivate and clean it up first')
        return SetParametersResult(successful=True)
