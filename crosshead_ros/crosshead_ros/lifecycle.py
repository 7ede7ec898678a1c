"""Driving managed (lifecycle) nodes from a bringup, through their standard services.

The suite's managed nodes (the drive node ``sim_node`` and ``controller_node``) offer the
services of rclpy.lifecycle: ``<node>/change_state``, ``<node>/get_state``,
``<node>/get_available_states``. A bringup for a real robot takes them through the states
in order: configure every managed node (parameters checked, backend connected, warmed up,
no torque), activate the controller, then the drive node last (the drives are enabled only
when a controller answers); at the end, deactivate the drive node first (zero torque,
drives disabled), then the controller. :class:`LifecycleClient` does one node's part.
"""
from __future__ import annotations

import time
from collections.abc import Callable

from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState

#: Transition labels -> ids (lifecycle_msgs/Transition).
TRANSITIONS = {
    "configure": Transition.TRANSITION_CONFIGURE, "cleanup": Transition.TRANSITION_CLEANUP,
    "activate": Transition.TRANSITION_ACTIVATE, "deactivate": Transition.TRANSITION_DEACTIVATE,
    "shutdown": Transition.TRANSITION_INACTIVE_SHUTDOWN,
}


class LifecycleError(RuntimeError):
    """A transition was refused, failed or timed out; the message names the node and the step."""


class LifecycleClient:
    """One managed node's lifecycle services, called from a bringup node.

    Args:
        node: the bringup's rclpy node.
        target: the managed node's name as a service prefix, e.g. "/crosshead/sim_node".
        spin: spins the bringup's executor for the given seconds (answers arrive through it).
    """

    def __init__(self, node, target: str, spin: Callable[[float], None]):
        self.target = target.rstrip("/")
        self._spin = spin
        self._change = node.create_client(ChangeState, f"{self.target}/change_state")
        self._get = node.create_client(GetState, f"{self.target}/get_state")

    def _call(self, client, request, timeout: float, what: str):
        deadline = time.monotonic() + timeout
        while not client.service_is_ready():
            if time.monotonic() > deadline:
                raise LifecycleError(f"{self.target}: no {client.srv_name} service within {timeout:.0f} s ({what})")
            self._spin(0.05)
        future = client.call_async(request)
        while not future.done():
            if time.monotonic() > deadline:
                raise LifecycleError(f"{self.target}: {what} did not answer within {timeout:.0f} s")
            self._spin(0.02)
        return future.result()

    def state(self, timeout: float = 10.0) -> str:
        """The node's current state label (unconfigured, inactive, active, finalized)."""
        return self._call(self._get, GetState.Request(), timeout, "get_state").current_state.label

    def change(self, transition: str, timeout: float = 60.0) -> None:
        """Take one transition ("configure", "activate", "deactivate", "cleanup", "shutdown").

        Raises:
            LifecycleError: the node refused or failed it (it says why in its log and
                /diagnostics), or it did not answer in time.
        """
        request = ChangeState.Request(transition=Transition(id=TRANSITIONS[transition]))
        if not self._call(self._change, request, timeout, transition).success:
            raise LifecycleError(f"{self.target}: {transition} failed (now {self.state()}); see its log")


def refuse_impossible_transitions(node) -> None:
    """Make a managed node refuse a transition its current state does not offer.

    rclpy's ``change_state`` service raises on such a request (activate from unconfigured,
    say), and an exception escaping a service callback ends the node's spin; wrapped, the
    request is answered with ``success = False`` and the node goes on.
    """
    service = node._service_change_state

    def change_state(request, response, _original=service.callback):
        try:
            return _original(request, response)
        except Exception as exc:    # not a transition of this state (rclpy raises RCLError)
            node.get_logger().warning(f"refused transition {request.transition.id} "
                                      f"'{request.transition.label}' from {node._state_machine.current_state[1]}: "
                                      f"{type(exc).__name__}: {exc}")
            response.success = False
            return response

    service.callback = change_state
