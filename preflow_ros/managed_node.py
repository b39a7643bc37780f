"""A managed (lifecycle) node's common part, as nav2's nodes share `nav2_util::LifecycleNode`: the transitions
and what each does to the node's state, its parameters, and the hold rule. `policy_node` is one.

- Parameters: one `Param` table (preflow_ros/interface/params.py), declared writable at start-up and read,
  validated, at every *configure*; while configured they cannot be set (they would not take effect until the
  next configure), and `fixed` rows never (they are read at start-up only). A bad value fails that configure,
  not the process.
- Transitions: *configure* builds everything (`configure_node`); a failure leaves the node unconfigured, alive,
  with the reason in `configure_error` and the log. *activate* / *deactivate* start and stop serving
  (`activate_node`, `deactivate_node`); *cleanup* releases what configure built (`release_node`); *shutdown*
  from any state releases too; an error in a transition releases and returns to unconfigured.
- Holds: leaving *active* (deactivate, shutdown, the process's exit) first sends one hold (`send_hold`) while
  the publishers are still active, so the robot is told to stay before the node stops answering.
- A transition the current state does not have (activate while unconfigured: a supervisor's ordinary mistake)
  is refused with success = false, as rclcpp refuses it; rclpy's `~/change_state` would raise out of the
  executor and end the process.
"""
from __future__ import annotations

from rcl_interfaces.msg import SetParametersResult
from rclpy.lifecycle import LifecycleNode, TransitionCallbackReturn

from preflow_ros.interface.params import Param, declare, read


class ManagedNode(LifecycleNode):
    """Subclasses implement `configure_node`, `release_node`, `send_hold` and, when they need them,
    `activate_node` / `deactivate_node`; `self.params` holds the values the last configure read."""

    def __init__(self, name: str, table: tuple[Param, ...]):
        super().__init__(name)
        self._refuse_impossible_transitions()
        self.table = table
        self.fixed = {spec.name for spec in table if spec.fixed}
        self.params = declare(self, table, read_only=False, validate=False)  # validated at configure
        self.add_on_set_parameters_callback(self._on_set_parameters)
        self.state, self.configure_error = "unconfigured", ""

    # ---- what a subclass provides ----
    def configure_node(self) -> None:
        """Build everything the node serves with from `self.params`; raise to fail the configure."""
        raise NotImplementedError

    def release_node(self) -> None:
        """Undo `configure_node` (also after a failed one: release what exists)."""
        raise NotImplementedError

    def send_hold(self, reason: str) -> None:
        """Send the safe output (stay), counted under `reason`."""
        raise NotImplementedError

    def activate_node(self) -> None:
        pass

    def deactivate_node(self) -> None:
        pass

    # ---- start-up ----
    def autostart(self) -> None:
        """Configure and activate, as a lifecycle manager would at start-up."""
        if self.trigger_configure() == TransitionCallbackReturn.SUCCESS:
            self.trigger_activate()

    # ---- the transitions ----
    def on_configure(self, state) -> TransitionCallbackReturn:
        try:
            self.params = read(self, self.table)
            self.configure_node()
        except Exception as e:  # noqa: BLE001 - any failure leaves the node unconfigured, alive, with the reason
            self.configure_error = f"{type(e).__name__}: {e}" if not isinstance(e, ValueError) else str(e)
            self.get_logger().error(f"configure failed, staying unconfigured: {self.configure_error}")
            self.release()
            return TransitionCallbackReturn.FAILURE
        self.configure_error, self.state = "", "inactive"
        return super().on_configure(state)

    def on_activate(self, state) -> TransitionCallbackReturn:
        self.state = "active"
        self.activate_node()
        return super().on_activate(state)

    def on_deactivate(self, state) -> TransitionCallbackReturn:
        self.send_hold("deactivate_holds")  # while the publishers are still active
        self.state = "inactive"
        self.deactivate_node()
        return super().on_deactivate(state)

    def on_cleanup(self, state) -> TransitionCallbackReturn:
        self.release()
        return super().on_cleanup(state)

    def on_shutdown(self, state) -> TransitionCallbackReturn:
        if self.state == "active":
            self.send_hold("shutdown_holds")
        self.release()
        self.state = "finalized"
        return super().on_shutdown(state)

    def on_error(self, state) -> TransitionCallbackReturn:
        self.get_logger().error("a transition raised; releasing everything and returning to unconfigured")
        self.release()
        return TransitionCallbackReturn.SUCCESS

    def release(self) -> None:
        self.release_node()
        self.state = "unconfigured"

    def hold_if_active(self, reason: str) -> None:
        """The process is exiting (SIGINT/SIGTERM): a hold if the node is serving."""
        if self.state == "active":
            self.send_hold(reason)

    # ---- parameters ----
    def _on_set_parameters(self, params) -> SetParametersResult:
        fixed = [p.name for p in params if p.name in self.fixed]
        if fixed:
            return SetParametersResult(successful=False, reason=f"{fixed} are read at start-up only")
        if self.state != "unconfigured":
            return SetParametersResult(successful=False, reason=f"the node is {self.state}: parameters take "
                                                                "effect at configure (deactivate, cleanup, set, "
                                                                "configure)")
        return SetParametersResult(successful=True)

    # ---- refused transitions ----
    def _refuse_impossible_transitions(self) -> None:
        """Wrap rclpy's `~/change_state` callback so a transition the state does not have answers success =
        false and leaves the node as it was (the rclpy service is private API: `_service_change_state`)."""
        from rclpy._rclpy_pybind11 import RCLError

        service = self._service_change_state
        original = service.callback

        def change_state(request, response):
            try:
                return original(request, response)
            except RCLError as e:
                self.get_logger().warn(f"refused transition {request.transition.id} "
                                       f"{request.transition.label!r} in state {self.state}: {e}")
                response.success = False
                return response

        service.callback = change_state
