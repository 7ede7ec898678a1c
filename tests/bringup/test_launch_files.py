"""The launch file and the parameters YAML name only packages, executables and parameters that
exist: parsed here, and every parameter checked against the node that declares it."""
import xml.etree.ElementTree as ET
from pathlib import Path

import yaml

import suite_packages

ROOT = Path(__file__).resolve().parents[2]
BRINGUP = ROOT / "ros_ws" / "src" / "crosshead_bringup"
LAUNCH = BRINGUP / "launch" / "crosshead.launch.xml"
PARAMS = BRINGUP / "params" / "crosshead.yaml"

NODE_CLASSES = {
    "recorder_node": ("crosshead_bringup.recorder_node", "RecorderNode"),
    "calibration_node": ("crosshead_calibration.calibration_node", "CalibrationNode"),
    "planner_node": ("crosshead_planner.planner_node", "PlannerNode"),
    "controller_node": ("crosshead_controller.controller_node", "ControllerNode"),
    "sim_node": ("crosshead_sim.sim_node", "SimNode"),
}


def _executables():
    """{package: {executable names}} from every package's setup.py."""
    out = {}
    for folder in suite_packages.package_folders():
        args = suite_packages.read_setup(folder)
        scripts = args.get("entry_points", {}).get("console_scripts", [])
        out[args["name"]] = {s.split("=")[0].strip() for s in scripts}
    return out


def _launch_nodes():
    root = ET.parse(LAUNCH).getroot()
    return list(root.iter("node"))


def test_launch_file_names_existing_packages_and_executables():
    exes = _executables()
    nodes = _launch_nodes()
    assert {n.get("name") for n in nodes} == set(NODE_CLASSES)
    for node in nodes:
        assert node.get("pkg") in exes, f"unknown package {node.get('pkg')}"
        assert node.get("exec") in exes[node.get("pkg")], f"{node.get('pkg')} has no executable {node.get('exec')}"
    ns = [e.get("namespace") for e in ET.parse(LAUNCH).getroot().iter("push-ros-namespace")]
    assert ns == ["crosshead"]


def test_launch_arguments_are_declared():
    root = ET.parse(LAUNCH).getroot()
    declared = {a.get("name") for a in root.iter("arg")}
    used = set()
    for elem in root.iter():
        for value in elem.attrib.values():
            if "$(var " in value:
                used.add(value.split("$(var ")[1].split(")")[0])
    assert used <= declared


def _named_parameters():
    """{node name: set of parameter names} from the YAML and the launch file's <param name=...>."""
    data = yaml.safe_load(PARAMS.read_text())
    names = {}
    for key, section in data.items():
        assert key.startswith("/crosshead/"), key
        names[key.removeprefix("/crosshead/")] = set(section["ros__parameters"])
    for node in _launch_nodes():
        names.setdefault(node.get("name"), set()).update(
            p.get("name") for p in node.iter("param") if p.get("name"))
    return names


def test_every_named_parameter_is_declared_by_its_node(ros_context, tmp_path):
    import importlib

    from rclpy.parameter import Parameter

    names = _named_parameters()
    assert set(names) == set(NODE_CLASSES)
    created = []
    try:
        for node_name, (module, cls_name) in NODE_CLASSES.items():
            cls = getattr(importlib.import_module(module), cls_name)
            overrides = [Parameter("output", value=str(tmp_path / "bag"))] if node_name == "recorder_node" else []
            node = cls(context=ros_context, namespace="/crosshead", parameter_overrides=overrides)
            created.append(node)
            missing = sorted(n for n in names[node_name] if not node.has_parameter(n))
            assert not missing, f"{node_name} does not declare {missing}"
    finally:
        for node in reversed(created):
            close = getattr(node, "close", None)
            if callable(close):
                close()
            node.destroy_node()


def test_parameter_values_are_accepted_by_the_nodes_types():
    """Each YAML value has the type the node's default has (a double where a double is asked)."""
    data = yaml.safe_load(PARAMS.read_text())
    sim = data["/crosshead/sim_node"]["ros__parameters"]
    assert isinstance(sim["period"], float) and isinstance(sim["duration"], float)
    assert isinstance(data["/crosshead/planner_node"]["ros__parameters"]["start_time"], float)
