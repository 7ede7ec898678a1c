"""The sim node as its own process (its console script), driven in lockstep from this process."""
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped
from rcl_interfaces.srv import SetParameters
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from std_srvs.srv import Trigger

import ros_helpers
from crosshead_model.plant import load_plant
from crosshead_model.plant_simulator import PlantSimulator
from crosshead_ros.conversions import stamp_to_ns
from crosshead_sim.torque_driver import TorqueDriver
from ros_helpers import executor_for, spin_until

ROOT = Path(__file__).resolve().parents[2]
TS_NS = 2_000_000


def sim_command():
    """The sim_node console script of .venv, else the module run with the source tree on the path."""
    script = ROOT / ".venv" / "bin" / "sim_node"
    if script.exists():
        return [str(script)], {}
    source = [str(ROOT / "crosshead_model"), str(ROOT / "sim_node")]
    probe = subprocess.run([sys.executable, "-c", "import crosshead_sim.sim_node"], capture_output=True,
                           env={**os.environ, "PYTHONPATH": os.pathsep.join(source)})
    if probe.returncode != 0:
        pytest.fail(f"neither {script} (run tools/ensure_venv.sh) nor `python -m crosshead_sim.sim_node` with "
                    f"PYTHONPATH={os.pathsep.join(source)} works: {probe.stderr.decode()[-500:]}")
    return [sys.executable, "-m", "crosshead_sim.sim_node"], {"PYTHONPATH": os.pathsep.join(source)}


class SimProcess:
    """sim_node in its own process on domain_id, stderr kept in a file."""

    def __init__(self, domain_id, tmp_path, *params):
        command, extra_env = sim_command()
        env = {**ros_helpers.ros_env(domain_id), **extra_env}
        self.log_path = tmp_path / "sim_node.log"
        self._log = open(self.log_path, "w")
        args = [*command, "--ros-args", *[a for p in params for a in ("-p", p)]]
        self.proc = subprocess.Popen(args, env=env, stdout=self._log, stderr=subprocess.STDOUT)

    def wait(self, timeout):
        try:
            return self.proc.wait(timeout=timeout)
        finally:
            self._log.close()

    @property
    def log(self):
        return self.log_path.read_text()

    def kill(self):
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()
        self._log.close()


class Watcher(TorqueDriver):
    """The torque driver plus the ground truth, to compare with an in-process replay."""

    def __init__(self, **kwargs):
        super().__init__(**kwargs)
        self.truth = {}
        self.create_subscription(PoseStamped, "ground_truth/pose", self._on_pose,
                                 QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))

    def _on_pose(self, msg):
        p = msg.pose
        self.truth[stamp_to_ns(msg.header.stamp.sec, msg.header.stamp.nanosec)] = np.array(
            [p.position.x, p.position.y, 2.0 * math.atan2(p.orientation.z, p.orientation.w)])


def test_sim_process_obeys_torques_in_lockstep_and_exits_after_duration(tmp_path):
    domain = 18
    pose0 = [0.01, -0.005, 0.05]
    sim = SimProcess(domain, tmp_path, "duration:=0.4", "seed:=3", f"initial_pose:={pose0}", "command_timeout:=0.2")
    try:
        with ros_helpers.ros_context(domain) as ctx:
            driver = Watcher(context=ctx)
            with executor_for(ctx, driver) as ex:
                assert spin_until(ex, lambda: sim.proc.poll() is not None, 60.0), sim.log
                spin_for_a_moment(ex)
        assert sim.wait(10) == 0, sim.log
    finally:
        sim.kill()
    assert "Traceback" not in sim.log
    states = {}
    for stamp, pos, vel, eff in driver.states:
        states.setdefault(stamp, (pos, vel, eff))
    assert sorted(states) == [k * TS_NS for k in range(201)]        # 200 steps, stamps k Ts exactly
    assert len(driver.answered) == 201 and driver.answered == sorted(states)
    # the same plant stepped here with the torques we sent predicts every sample
    ref = PlantSimulator(load_plant(seed=3), period=0.002, initial_pose=pose0)
    np.testing.assert_array_equal(states[0][0], ref.read().positions)
    worst = 0.0
    for k in range(200):
        ref.step(driver.sent[k])
        pos, vel, eff = states[(k + 1) * TS_NS]
        np.testing.assert_array_equal(pos, ref.read().positions)
        np.testing.assert_array_equal(eff, ref.read().efforts)
        np.testing.assert_allclose(vel, ref.read().velocities, rtol=0, atol=1e-12)
        if (k + 1) * TS_NS in driver.truth:
            worst = max(worst, np.abs(driver.truth[(k + 1) * TS_NS] - ref.pose).max())
    assert len(driver.truth) >= 190 and worst < 1e-9
    assert np.abs(ref.pose - pose0).max() > 1e-4                     # the torques moved it


def spin_for_a_moment(ex, seconds=0.2):
    deadline = time.monotonic() + seconds
    while time.monotonic() < deadline:
        ex.spin_once(timeout_sec=0.01)


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_sim_process_stops_cleanly_on_a_signal(tmp_path, sig):
    domain = 19
    sim = SimProcess(domain, tmp_path, "command_timeout:=0.2")
    try:
        with ros_helpers.ros_context(domain) as ctx:
            driver = TorqueDriver(context=ctx)
            with executor_for(ctx, driver) as ex:
                assert spin_until(ex, lambda: len(driver.answered) >= 50, 60.0), sim.log
                # the services answer from the node's own executor
                params = driver.create_client(SetParameters, "/sim_node/set_parameters")
                reset = driver.create_client(Trigger, "/sim_node/reset")
                assert spin_until(ex, lambda: params.service_is_ready() and reset.service_is_ready(), 10.0)
                future = params.call_async(SetParameters.Request(
                    parameters=[Parameter("stop_timeout", value=0.01).to_parameter_msg()]))
                assert spin_until(ex, future.done, 10.0)
                result = future.result().results[0]
                assert not result.successful and "command_timeout" in result.reason
                answered = len(driver.answered)
                future = reset.call_async(Trigger.Request())
                assert spin_until(ex, future.done, 10.0) and future.result().success
                assert spin_until(ex, lambda: len(driver.answered) >= answered + 20, 10.0)
                sim.proc.send_signal(sig)
                assert spin_until(ex, lambda: sim.proc.poll() is not None, 20.0), sim.log
        assert sim.wait(10) == 0, sim.log
    finally:
        sim.kill()
    assert "Traceback" not in sim.log


def test_sim_process_refuses_an_invalid_parameter_with_a_clear_message(tmp_path):
    sim = SimProcess(19, tmp_path, "period:=0.0")
    try:
        code = sim.wait(60)
    finally:
        sim.kill()
    assert code == 2
    assert "parameter 'period'" in sim.log and "0.0001 .. 1.0" in sim.log
    assert "Traceback" not in sim.log
