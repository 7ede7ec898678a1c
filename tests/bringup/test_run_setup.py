"""How a run sets up its processes: the Fast DDS profile, the CPUs, the quick way out.

``launcher.run_profile`` hands every participant of a run (the CLI's and, through
``ros_environment``, its children's) a profile with frequent start-up announcements and
frequent heartbeats, and leaves the environment as it found it; ``leave_process`` ends a
process with its exit code and loses nothing it printed; ``launcher.cpu_plan`` gives the
loop's nodes a CPU of their own.
"""
import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

from crosshead_bringup.launcher import PROFILES_VARIABLES, RUN_PROFILE, cpu_plan, ros_environment, run_profile

NS = {"p": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}


def _seconds(element) -> float:
    return int(element.find("p:sec", NS).text) + 1e-9 * int(element.find("p:nanosec", NS).text)


def test_the_profile_is_fast_dds_xml_with_the_stated_settings():
    root = ET.fromstring(RUN_PROFILE)
    participant = root.find("p:participant", NS)
    assert participant.get("is_default_profile") == "true"
    announcements = participant.find("p:rtps/p:builtin/p:discovery_config/p:initialAnnouncements", NS)
    count, period = int(announcements.find("p:count", NS).text), _seconds(announcements.find("p:period", NS))
    assert period == 0.1
    assert count * period >= 5.0          # covers the nodes' imports, a few seconds on a busy machine
    writer = root.find("p:data_writer", NS)
    assert writer.get("is_default_profile") == "true"
    assert _seconds(writer.find("p:times/p:heartbeatPeriod", NS)) == 0.1


def test_inside_the_block_children_get_the_profile_and_after_it_nobody(monkeypatch):
    for name in PROFILES_VARIABLES:
        monkeypatch.delenv(name, raising=False)
    with run_profile():
        path = Path(os.environ["FASTRTPS_DEFAULT_PROFILES_FILE"])
        assert path.read_text() == RUN_PROFILE
        assert ros_environment(7)["FASTRTPS_DEFAULT_PROFILES_FILE"] == str(path)
    assert "FASTRTPS_DEFAULT_PROFILES_FILE" not in os.environ
    assert not path.exists()
    assert "FASTRTPS_DEFAULT_PROFILES_FILE" not in ros_environment(7)


def test_a_profile_the_user_chose_stays_in_charge(monkeypatch, tmp_path):
    mine = tmp_path / "mine.xml"
    monkeypatch.setenv("FASTDDS_DEFAULT_PROFILES_FILE", str(mine))
    monkeypatch.delenv("FASTRTPS_DEFAULT_PROFILES_FILE", raising=False)
    with run_profile():
        assert "FASTRTPS_DEFAULT_PROFILES_FILE" not in os.environ
        assert ros_environment(7)["FASTDDS_DEFAULT_PROFILES_FILE"] == str(mine)


def test_the_environment_is_restored_when_the_block_raises(monkeypatch):
    for name in PROFILES_VARIABLES:
        monkeypatch.delenv(name, raising=False)
    try:
        with run_profile():
            raise RuntimeError("a run that failed")
    except RuntimeError:
        pass
    assert "FASTRTPS_DEFAULT_PROFILES_FILE" not in os.environ


def test_leave_process_keeps_the_exit_code_and_what_was_printed():
    program = ("import sys\nfrom crosshead_ros.main import leave_process\n"
               "print('to stdout', end='')\nprint('to stderr', end='', file=sys.stderr)\n"
               "leave_process(3)\nprint('never')\n")
    done = subprocess.run([sys.executable, "-c", program], capture_output=True, text=True, timeout=60)
    assert done.returncode == 3
    assert done.stdout == "to stdout"
    assert done.stderr == "to stderr"


def test_leave_process_flushes_a_redirected_stdout(tmp_path):
    # a node's output goes to its log file, block-buffered unless PYTHONUNBUFFERED is set
    log = tmp_path / "node.log"
    program = "from crosshead_ros.main import leave_process\nprint('last words')\nleave_process(0)\n"
    env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}
    with log.open("w") as out:
        done = subprocess.run([sys.executable, "-c", program], stdout=out, env=env, timeout=60)
    assert done.returncode == 0
    assert log.read_text() == "last words\n"


NAMES = ["recorder_node", "calibration_node", "planner_node", "controller_node", "sim_node"]
LOOP = ("sim_node", "controller_node")


def test_the_loop_gets_a_cpu_of_its_own_and_everything_else_the_rest():
    plan = cpu_plan(NAMES, LOOP, cpus=[0, 1])
    assert plan["sim_node"] == plan["controller_node"] == {1}
    assert plan["recorder_node"] == plan["calibration_node"] == plan["planner_node"] == plan[""] == {0}
    wide = cpu_plan(NAMES, LOOP, cpus=[2, 5, 7, 3])
    assert wide["sim_node"] == {7}
    assert wide["recorder_node"] == wide[""] == {2, 3, 5}
    for cpus in wide.values():
        assert cpus and cpus <= {2, 3, 5, 7}


def test_one_cpu_pins_nothing():
    assert cpu_plan(NAMES, LOOP, cpus=[3]) == {}


def test_by_default_the_plan_uses_the_cpus_this_process_may_use():
    plan = cpu_plan(NAMES, LOOP)
    allowed = os.sched_getaffinity(0)
    if len(allowed) < 2:
        assert plan == {}
    else:
        assert plan["sim_node"] | plan[""] == allowed and not plan["sim_node"] & plan[""]
