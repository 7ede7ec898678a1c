"""End to end through the ROS nodes in separate processes: sim_node and controller_node in
lockstep (DESIGN §3), a trajectory from this test, ground truth checked against it by stamp.
"""
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import rclpy
from controller_helpers import circle_trajectory
from geometry_msgs.msg import PoseStamped
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import JointState
from trajectory_msgs.msg import JointTrajectory

from crosshead_ros.conversions import trajectory_to_msg
from ros_helpers import executor_for, next_domain_id, ros_context, ros_env, spin_until

#: one domain for this module's two tests, drawn like every other test's
DOMAIN = next_domain_id()
BIN = Path(sys.executable).parent


# a namespace of this test alone: other runs on the same domain cannot cross-talk
NAMESPACE = f"/e2e_{os.getpid()}"


def _start(executable, params, env):
    exe = BIN / executable
    assert exe.exists(), f"{exe} is not installed (tools/ensure_venv.sh installs it)"
    args = [str(exe), "--ros-args", "--log-level", "warn", "-r", f"__ns:={NAMESPACE}"]
    for k, v in params.items():
        args += ["-p", f"{k}:={v}"]
    return subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def _stop(proc):
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)
    return proc.stdout.read() if proc.stdout else ""


@pytest.mark.timeout(180)
def test_sim_and_controller_nodes_track_a_trajectory_in_lockstep():
    env = ros_env(DOMAIN)
    traj = circle_trajectory(cruise=0.4, start_time=1.0)
    duration = traj.end_time + 0.1
    procs = []
    with ros_context(DOMAIN) as ctx:
        probe = rclpy.create_node("e2e_probe", namespace=NAMESPACE, context=ctx)
        poses, commands = [], []
        probe.create_subscription(PoseStamped, "ground_truth/pose", poses.append,
                                  QoSProfile(depth=5000, reliability=ReliabilityPolicy.RELIABLE))
        probe.create_subscription(JointState, "drive_commands", commands.append,
                                  QoSProfile(depth=5000, reliability=ReliabilityPolicy.RELIABLE))
        pub = probe.create_publisher(JointTrajectory, "trajectory", QoSProfile(
            depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        pub.publish(trajectory_to_msg(traj))
        try:
            with executor_for(ctx, probe) as executor:
                procs.append(_start("controller_node", {"strategy": "idc", "use_sim_time": "true"}, env))
                assert spin_until(executor, lambda: pub.get_subscription_count() > 0, timeout_sec=30.0), \
                    "controller_node did not subscribe to trajectory"
                spin_until(executor, lambda: False, timeout_sec=1.0)    # let the latched plan arrive
                sim = _start("sim_node", {"duration": f"{duration:.3f}", "publish_markers": "false",
                                          "start_timeout": "60.0"}, env)
                procs.append(sim)
                t0 = time.monotonic()
                finished = spin_until(executor, lambda: sim.poll() is not None, timeout_sec=120.0)
                wall = time.monotonic() - t0
                spin_until(executor, lambda: False, timeout_sec=0.5)
                assert finished, "sim_node did not finish its run"
                out = sim.stdout.read()
                assert sim.returncode == 0, out
        finally:
            logs = [_stop(p) for p in procs]
    steps = int(round(duration / 0.002))
    stamps = np.array([c.header.stamp.sec + c.header.stamp.nanosec * 1e-9 for c in commands])
    assert len(commands) > 0.9 * steps, logs
    # one answer per state, in order; a state the sim re-published (its command was lost while
    # discovery was still matching the topics) is answered again with the same stamp
    assert np.all(np.diff(stamps) >= 0)
    assert np.unique(stamps).size > 0.9 * steps and stamps.size - np.unique(stamps).size < 20
    t = np.array([p.header.stamp.sec + p.header.stamp.nanosec * 1e-9 for p in poses])
    xy = np.array([[p.pose.position.x, p.pose.position.y] for p in poses])
    assert len(poses) > 0.9 * steps
    ref, _, _ = traj.sample_many(t)
    err = np.hypot(*(xy - ref[:, :2]).T)
    moving = (t > traj.start_time) & (t < traj.end_time)
    assert np.ptp(ref[moving, 0]) > 0.05                      # it did move along the circle
    assert np.max(err) < 1.0e-3, f"max tracking error {np.max(err) * 1e3:.3f} mm"
    print(f"end to end: {steps} steps in {wall:.1f} s wall (rtf {duration / wall:.2f}), "
          f"max error {np.max(err) * 1e3:.3f} mm")


@pytest.mark.parametrize("param,expect", [("antibacklash_sign:=[1,-1,1,-1]", "list of 4 doubles"),
                                          ("strategy:=bogus", "strategy must be one of")])
def test_controller_node_refuses_bad_startup_parameters_with_a_reason(param, expect):
    exe = BIN / "controller_node"
    assert exe.exists(), f"{exe} is not installed (tools/ensure_venv.sh installs it)"
    proc = subprocess.run([str(exe), "--ros-args", "-p", param], env=ros_env(DOMAIN), capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 2
    assert expect in proc.stderr
