"""crosshead_ros start-up refusals: a string-array parameter of another type and a refused
rclpy parameter (use_sim_time) end in StartupError, so that ``run_node`` exits 2 with a
reason naming the parameter instead of a traceback."""
import re
import subprocess
import sys

import pytest

import ros_helpers


@pytest.mark.parametrize("value, got", [([1, 2], "got [1, 2]"), (True, "got True"), (2.5, "got 2.5")])
def test_a_string_array_of_another_type_is_a_startup_error(ros_context, value, got):
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from crosshead_ros.errors import StartupError
    from crosshead_ros.parameters import declare_string_array

    node = Node("probe", context=ros_context, parameter_overrides=[Parameter("topics", value=value)])
    try:
        with pytest.raises(StartupError, match=re.escape(f"parameter 'topics': expected a list of topic names, {got}")):
            declare_string_array(node, "topics", "topics to read", expected="a list of topic names")
    finally:
        node.destroy_node()


def test_a_string_array_is_read_and_unset_means_empty(ros_context):
    from rclpy.node import Node
    from rclpy.parameter import Parameter

    from crosshead_ros.parameters import declare_string_array

    node = Node("probe", context=ros_context, parameter_overrides=[Parameter("topics", value=["a", "/b"])])
    try:
        assert declare_string_array(node, "topics", "d") == ["a", "/b"]
        assert declare_string_array(node, "exclude", "d") == []
    finally:
        node.destroy_node()


PROBE = ("import sys\n"
         "from rclpy.node import Node\n"
         "from crosshead_ros.main import run_node\n"
         "sys.exit(run_node(lambda: Node('probe_node'), 'probe_node', sys.argv))\n")


def test_run_node_exits_2_when_rclpy_refuses_its_own_parameter(ros_domain_id):
    proc = subprocess.run([sys.executable, "-c", PROBE, "--ros-args", "-p", "use_sim_time:=5"],
                          capture_output=True, text=True, timeout=60, env=ros_helpers.ros_env(ros_domain_id))
    assert proc.returncode == 2, proc.stderr
    assert "probe_node: cannot start:" in proc.stderr and "use_sim_time" in proc.stderr
    assert "expecting type 'BOOL'" in proc.stderr and "Traceback" not in proc.stderr
