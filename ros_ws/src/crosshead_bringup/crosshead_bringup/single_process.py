"""``crosshead run --single-process``: every node of the suite in this process, one executor.

The same node classes and parameters as the multi-process run, on a private domain; the
lockstep loop then runs through the executor instead of between processes.
"""
from __future__ import annotations

import importlib
import sys
import time

from .launcher import NodeSpec, private_domain_id
from .suite import NAMESPACE

_CLASSES = {
    "recorder_node": "RecorderNode", "calibration_node": "CalibrationNode", "planner_node": "PlannerNode",
    "controller_node": "ControllerNode", "sim_node": "SimNode",
}


def run_single_process(nodes: list[NodeSpec], params: dict[str, dict], duration: float) -> int:
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    context = Context()
    rclpy.init(context=context, domain_id=private_domain_id())
    executor = SingleThreadedExecutor(context=context)
    created = []
    try:
        for spec in nodes:
            cls = getattr(importlib.import_module(spec.module), _CLASSES[spec.name])
            overrides = [Parameter(k, value=v) for k, v in params[spec.name].items()
                         if not (spec.name == "sim_node" and k == "use_sim_time")]
            node = cls(context=context, namespace=NAMESPACE, parameter_overrides=overrides)
            created.append(node)
            executor.add_node(node)
            # let discovery settle so the next node finds this one's latched topics
            end = time.monotonic() + 0.3
            while time.monotonic() < end:
                executor.spin_once(timeout_sec=0.05)
        sim = created[-1]
        last = -1.0
        while not sim.done.done():
            executor.spin_once(timeout_sec=0.1)
            if sim.step * sim.period - last >= 0.5:
                last = sim.step * sim.period
                sys.stderr.write(f"\r{last:6.2f}/{duration:.2f} s sim")
                sys.stderr.flush()
        sys.stderr.write("\n")
        return 0 if sim.state == "finished" else 1
    except KeyboardInterrupt:
        return 130
    finally:
        from .recorder_node import RecorderNode, drain
        for node in created:
            if isinstance(node, RecorderNode):
                drain(executor, node)
        for node in reversed(created):
            close = getattr(node, "close", None)
            if callable(close):
                close()
            executor.remove_node(node)
            node.destroy_node()
        executor.shutdown()
        context.try_shutdown()
