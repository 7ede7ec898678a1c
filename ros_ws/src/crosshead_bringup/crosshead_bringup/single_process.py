"""``crosshead run --single-process``: every node of the suite in this process, one executor.

The same node classes and parameters as the multi-process run, on a private domain; the
lockstep loop then runs through the executor instead of between processes.
"""
from __future__ import annotations

import importlib
import signal
import sys
import time
import traceback

from crosshead_ros.main import make_executor

from .launcher import NodeSpec, private_domain_id
from .run import (
    EXIT_FAILED,
    EXIT_SIGINT,
    EXIT_SIGTERM,
    RunOutcome,
    RunStopped,
    StopSignals,
    _Progress,
    is_final_calibration_status,
    unconnected,
)
from .suite import MANAGED_NODES, NAMESPACE

_CLASSES = {
    "recorder_node": "RecorderNode", "calibration_node": "CalibrationNode", "planner_node": "PlannerNode",
    "controller_node": "ControllerNode", "sim_node": "SimNode",
}


def run_single_process(nodes: list[NodeSpec], params: dict[str, dict], duration: float,
                       final_calibration_timeout: float = 30.0) -> RunOutcome:
    """Run the nodes in one executor until the sim reaches ``duration``; then wait for the
    calibration's final estimate, drain the recorder and destroy every node.

    Returns:
        How the run ended; the loop's achieved real-time factor is printed.
    """
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.context import Context
    from rclpy.lifecycle import TransitionCallbackReturn
    from rclpy.parameter import Parameter
    from rclpy.signals import SignalHandlerOptions

    context = Context()
    rclpy.init(context=context, domain_id=private_domain_id(), signal_handler_options=SignalHandlerOptions.NO)
    # the events executor dispatches a callback in microseconds where the Python one spends
    # about 100 us a spin: in one process with five nodes, that is the loop's speed
    executor = make_executor(context)
    created = []
    outcome = RunOutcome()
    progress = _Progress(duration)
    final_seen = []
    with StopSignals() as stop:
        try:
            for spec in nodes:
                cls = getattr(importlib.import_module(spec.module), _CLASSES[spec.name])
                overrides = [Parameter(k, value=v) for k, v in params[spec.name].items()
                             if not (spec.name == "sim_node" and k == "use_sim_time")]
                node = cls(context=context, namespace=NAMESPACE, parameter_overrides=overrides)
                created.append(node)
                executor.add_node(node)
            by_name = {spec.name: node for spec, node in zip(nodes, created)}
            names = list(by_name)

            def transition(pairs):
                for name, step in pairs:
                    if name in by_name and getattr(by_name[name], f"trigger_{step}")() \
                            != TransitionCallbackReturn.SUCCESS:
                        raise RuntimeError(f"{name}: {step} failed; see its log above")

            transition([(n, "configure") for n in MANAGED_NODES])
            # every subscription of the loop matched (and the latched trajectory delivered)
            deadline = time.monotonic() + 60.0
            while unconnected(created[0], names) and time.monotonic() < deadline:
                executor.spin_once(timeout_sec=0.05)
                stop.check()
            end = time.monotonic() + 0.2
            while time.monotonic() < end:
                executor.spin_once(timeout_sec=0.05)
            # the controller answers before the drives are enabled
            transition([("controller_node", "activate"), ("sim_node", "activate")])
            sim = by_name["sim_node"]
            watcher = created[0]
            watcher.create_subscription(
                DiagnosticArray, "/diagnostics",
                lambda msg: final_seen.extend(s for s in msg.status if is_final_calibration_status(s)), 50)
            loop_start = first_step = None
            while not sim.done.done():
                executor.spin_once(timeout_sec=0.1)
                stop.check()
                if loop_start is None and sim.step > 0:
                    loop_start, first_step = time.monotonic(), sim.step
                progress.sim_time = sim.step * sim.period
                progress.draw()
            loop_wall = time.monotonic() - loop_start if loop_start is not None else 0.0
            progress.done()
            if loop_wall > 0:
                print(f"crosshead run: loop at {(sim.step - first_step) * sim.period / loop_wall:.2f}x real time "
                      f"({(sim.step - first_step) * sim.period:.2f} s sim in {loop_wall:.2f} s)", file=sys.stderr)
            if sim.state != "finished":
                outcome = RunOutcome(EXIT_FAILED, f"sim_node {sim.state}: {sim.fault_message}")
            # the finished sim publishes nothing more; the calibration's final solve follows
            executor.remove_node(sim)
            if any(spec.name == "calibration_node" for spec in nodes):
                deadline = time.monotonic() + final_calibration_timeout
                while not final_seen and time.monotonic() < deadline:
                    executor.spin_once(timeout_sec=0.05)
                    stop.check()
            by_name["controller_node"].trigger_deactivate()
        except RunStopped as exc:
            progress.done()
            print(f"\ncrosshead run: {'interrupted' if exc.signum == signal.SIGINT else 'terminated'}",
                  file=sys.stderr)
            outcome = RunOutcome(EXIT_SIGINT if exc.signum == signal.SIGINT else EXIT_SIGTERM, f"stopped by {exc}")
        except Exception as exc:
            progress.done()
            traceback.print_exc()
            outcome = RunOutcome(EXIT_FAILED, f"internal error: {type(exc).__name__}: {exc}")
        finally:
            # a signal from here on only says that the clean-up is bounded
            sims = [node for node in created if node.get_name() == "sim_node" and node in executor.get_nodes()]
            for sim_node in sims:
                executor.remove_node(sim_node)      # the drives stop first: no more steps
            from .recorder_node import RecorderNode, drain
            for node in created:
                if isinstance(node, RecorderNode):
                    drain(executor, node)
            for node in reversed(created):
                close = getattr(node, "close", None)
                if callable(close):
                    close()
                if node in executor.get_nodes():
                    executor.remove_node(node)
                node.destroy_node()
            executor.shutdown()
            context.try_shutdown()
    return outcome
