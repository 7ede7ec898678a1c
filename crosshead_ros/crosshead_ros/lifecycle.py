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


#: The state each transition leads to.
GOALS = {"configure": "inactive", "cleanup": "unconfigured", "activate": "active", "deactivate": "inactive",
         "shutdown": "finalized"}


class LifecycleClient:
    """One managed node's lifecycle services, called from a bringup node.

    A service answer can be lost while discovery is still under way (the server does not yet
    know the client's reader: Fast DDS then drops the response), so a call that goes
    unanswered for ``retry_after`` seconds is followed by a look at the node's state: if the
    transition has happened, that is the answer; if not, the request goes out again.

    Args:
        node: the bringup's rclpy node.
        target: the managed node's name as a service prefix, e.g. "/crosshead/sim_node".
        spin: spins the bringup's executor for the given seconds (answers arrive through it).
        retry_after: how long one request waits for its answer [s].
    """

    def __init__(self, node, target: str, spin: Callable[[float], None], retry_after: float = 2.0):
        self.target = target.rstrip("/")
        self._spin = spin
        self._retry_after = retry_after
        self._change = node.create_client(ChangeState, f"{self.target}/change_state")
        self._get = node.create_client(GetState, f"{self.target}/get_state")

    def _call_once(self, client, request, deadline: float, what: str):
        """The answer to one request, or None when none came within retry_after."""
        while not client.service_is_ready():
            if time.monotonic() > deadline:
                raise LifecycleError(f"{self.target}: no {client.srv_name} service ({what})")
            self._spin(0.05)
        future = client.call_async(request)
        until = min(deadline, time.monotonic() + self._retry_after)
        while not future.done() and time.monotonic() < until:
            self._spin(0.02)
        if not future.done():
            future.cancel()
            return None
        return future.result()

    def state(self, timeout: float = 10.0) -> str:
        """The node's current state label (unconfigured, inactive, active, finalized)."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            answer = self._call_once(self._get, GetState.Request(), deadline, "get_state")
            if answer is not None:
                return answer.current_state.label
        raise LifecycleError(f"{self.target}: get_state did not answer within {timeout:.0f} s")

    def ready(self) -> bool:
        """Are the node's lifecycle services up?"""
        return self._change.service_is_ready() and self._get.service_is_ready()

    def send(self, transition: str):
        """Send a transition request without waiting: its future, or None while the service
        is not up yet (``change`` then waits for it)."""
        if not self._change.service_is_ready():
            return None
        return self._change.call_async(ChangeState.Request(transition=Transition(id=TRANSITIONS[transition])))

    def change(self, transition: str, timeout: float = 60.0, *, sent=None) -> None:
        """Take one transition ("configure", "activate", "deactivate", "cleanup", "shutdown").

        Args:
            sent: the future of a request already sent with ``send`` (several nodes can then
                take their transitions at the same time).

        Raises:
            LifecycleError: the node refused or failed it (it says why in its log and
                /diagnostics), or it did not answer in time.
        """
        deadline = time.monotonic() + timeout
        request = ChangeState.Request(transition=Transition(id=TRANSITIONS[transition]))
        while time.monotonic() < deadline:
            if sent is not None:        # a request already out (``send``): its answer first
                until = time.monotonic() + self._retry_after
                while not sent.done() and time.monotonic() < until:
                    self._spin(0.02)
                answer, sent = (sent.result() if sent.done() else None), None
            else:
                answer = self._call_once(self._change, request, deadline, transition)
            if answer is not None and answer.success:
                return
            state = self.state(timeout=max(1.0, deadline - time.monotonic()))
            if state == GOALS[transition]:
                return                  # done; only its answer was lost
            if answer is not None:
                raise LifecycleError(f"{self.target}: {transition} failed (now {state}); see its log")
        raise LifecycleError(f"{self.target}: {transition} did not answer within {timeout:.0f} s")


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
