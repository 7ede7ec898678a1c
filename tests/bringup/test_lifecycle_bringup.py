"""How a bringup for a real robot takes the managed nodes through their lifecycle: the drive
node (sim_node, whatever its backend) and controller_node start unconfigured (autostart
false) as separate processes; the bringup configures both, activates the controller, then
the drive node last; deactivates the drive node first (zero torque, drives disabled), then
the controller. crosshead run does the same (crosshead_ros.lifecycle.LifecycleClient)."""
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest
import rclpy
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState

from crosshead_ros.lifecycle import LifecycleClient, LifecycleError
from ros_helpers import executor_for, next_domain_id, ros_context, ros_env, spin_until

BIN = Path(sys.executable).parent


def _start(executable, namespace, env, **params):
    args = [str(BIN / executable), "--ros-args", "--log-level", "warn", "-r", f"__ns:={namespace}",
            "-p", "autostart:=false"] + [a for k, v in params.items() for a in ("-p", f"{k}:={v}")]
    return subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _stop(proc):
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@pytest.mark.timeout(180)
def test_a_bringup_drives_the_managed_nodes_through_their_services():
    domain = next_domain_id()
    namespace = f"/lifecycle_{os.getpid()}"
    env = ros_env(domain)
    procs = [_start("controller_node", namespace, env, use_sim_time="true"),
             _start("sim_node", namespace, env, publish_markers="false", command_timeout="0.2")]
    try:
        with ros_context(domain) as ctx:
            probe = rclpy.create_node("bringup", namespace=namespace, context=ctx)
            states, commands = [], []
            qos = QoSProfile(depth=5000, reliability=ReliabilityPolicy.RELIABLE)
            probe.create_subscription(JointState, "joint_states", states.append, qos)
            probe.create_subscription(JointState, "drive_commands", commands.append, qos)
            with executor_for(ctx, probe) as ex:
                def spin(seconds):
                    spin_until(ex, lambda: False, timeout_sec=seconds)
                sim = LifecycleClient(probe, f"{namespace}/sim_node", spin)
                controller = LifecycleClient(probe, f"{namespace}/controller_node", spin)
                assert sim.state(timeout=60.0) == "unconfigured"
                assert controller.state(timeout=60.0) == "unconfigured"
                with pytest.raises(LifecycleError, match="activate failed"):
                    sim.change("activate")               # not from unconfigured
                sim.change("configure")
                controller.change("configure")
                assert (sim.state(), controller.state()) == ("inactive", "inactive")
                spin(0.5)
                assert states == []                      # lockstep: no steps while the drives are disabled
                controller.change("activate")
                sim.change("activate")                   # the drive node last
                assert spin_until(ex, lambda: len(states) > 200, 30.0)
                sim.change("deactivate")                 # the drive node first
                spin(0.3)
                count = len(states)
                spin(0.5)
                assert len(states) == count              # zero torque, drives disabled: no more steps
                controller.change("deactivate")
                assert (sim.state(), controller.state()) == ("inactive", "inactive")
                # again, in the same order: the loop goes on from the same sim time
                controller.change("activate")
                sim.change("activate")
                assert spin_until(ex, lambda: len(states) > count + 100, 30.0)
                stamps = [m.header.stamp.sec * 10**9 + m.header.stamp.nanosec for m in states]
                assert stamps == sorted(stamps)
                assert {(c.header.stamp.sec, c.header.stamp.nanosec) for c in commands} >= \
                    {(m.header.stamp.sec, m.header.stamp.nanosec) for m in states[:count - 1]}
                sim.change("deactivate")
                controller.change("deactivate")
            probe.destroy_node()
    finally:
        for proc in procs:
            _stop(proc)
    assert [p.returncode for p in procs] == [0, 0]
