"""Malformed input for every input of the suite's nodes, to throw at a running suite.

What a node must survive (README "Robustness"): for each topic a node subscribes, messages
with NaN, inf and +-1e308 in every numeric field, empty, short, long and mismatched arrays,
wrong, missing and duplicate names, zero and non-normalised quaternions, stamps far in the
past or future, non-monotonic or duplicate ``time_from_start``, and very large messages;
for each node, every declared parameter set to a wrong type and to out-of-range values,
alone and in batches; and the services called again and again while the robot moves.

Every message made here is malformed on purpose (none would be accepted as a valid command,
trajectory or path), so a run under fuzzing still completes. The one exception the suite
defines, a NaN encoder reading in ``joint_states`` ("no reading from that drive"), is valid
and is sent too: the controller answers it, stamped with a time the sim does not wait for.

:class:`SuiteFuzzer` publishes bounded bursts from a node of its own and counts what it sent
per input; ``bench/fuzz_suite.py`` and the end-to-end fuzz test use it.
"""
from __future__ import annotations

import math
import random
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field

from builtin_interfaces.msg import Duration, Time
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path
from rcl_interfaces.msg import Parameter as ParameterMsg
from rcl_interfaces.msg import ParameterDescriptor, ParameterType, ParameterValue
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray, Header
from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

from .suite import NAMESPACE

#: Numbers no field may hold (NaN in joint_states positions excepted, see the module doc).
BAD_NUMBERS = (math.nan, math.inf, -math.inf, 1e308, -1e308)
DRIVES = ("drive_1", "drive_2", "drive_3", "drive_4")
AXES = ("x", "y", "psi")
#: Stamps no run reaches or has passed: the far past (0 s, 1 ns) and the far future.
BAD_STAMPS = ((0, 1), (2**31 - 1, 999_999_999), (4_000_000_000, 0))


def _time(sec: int, nanosec: int) -> Time:
    return Time(sec=int(sec) % 2**31, nanosec=int(nanosec))


def _far_stamp(rng: random.Random) -> Time:
    return _time(*rng.choice(BAD_STAMPS))


# -- joint states (controller, calibration; drive_commands to the sim have the same type) -----
def joint_states(rng: random.Random) -> Iterator[tuple[str, JointState]]:
    """Malformed JointState messages (and NaN readings, which are valid: "no reading")."""
    def state(names=DRIVES, position=(0.1, 0.2, 0.3, 0.4), velocity=(0.0,) * 4, effort=(0.0,) * 4,
              stamp=None) -> JointState:
        msg = JointState()
        msg.header.stamp = stamp or _far_stamp(rng)
        msg.name = list(names)
        msg.position = [float(v) for v in position]
        msg.velocity = [float(v) for v in velocity]
        msg.effort = [float(v) for v in effort]
        return msg

    for value in BAD_NUMBERS:
        i = rng.randrange(4)
        for field_name in ("position", "velocity", "effort"):
            values = [0.1, 0.2, 0.3, 0.4]
            values[i] = value
            yield f"{field_name}={value}", state(**{field_name: values})
    for n in (0, 3, 5, 1000):
        yield f"position of length {n}", state(position=[0.1] * n)
        yield f"velocity of length {n}", state(velocity=[0.0] * n)
    yield "no names", state(names=())
    yield "a missing name", state(names=DRIVES[:3], position=(0.1, 0.2, 0.3))
    yield "a duplicate name", state(names=("drive_1", "drive_1", "drive_3", "drive_4"))
    yield "an unknown name", state(names=("drive_1", "drive_2", "drive_3", "wheel"))
    yield "names and positions mismatched", state(names=DRIVES + ("drive_5",))
    yield "a long name", state(names=("d" * 10_000,) + DRIVES[1:])


def drive_commands(rng: random.Random) -> Iterator[tuple[str, JointState]]:
    """Malformed drive commands: every stamp is one the sim does not wait for, or the
    content is unusable."""
    for label, msg in joint_states(rng):
        yield label, msg
    for value in BAD_NUMBERS:
        msg = JointState()
        msg.header.stamp = _far_stamp(rng)
        msg.name = list(DRIVES)
        msg.effort = [value, 0.0, 0.0, 0.0]
        yield f"effort={value}", msg


def effort_commands(rng: random.Random) -> Iterator[tuple[str, Float64MultiArray]]:
    """Malformed ros2_control forward commands (read by the sim in free-run only)."""
    for n in (0, 3, 5, 1000):
        yield f"{n} efforts", Float64MultiArray(data=[0.0] * n)
    for value in BAD_NUMBERS:
        yield f"effort={value}", Float64MultiArray(data=[value, 0.0, 0.0, 0.0])


# -- trajectories (controller) -----------------------------------------------------------------
def _point(t: float, positions=(0.0, 0.0, 0.0), velocities=(0.0,) * 3,
           accelerations=(0.0,) * 3) -> JointTrajectoryPoint:
    p = JointTrajectoryPoint()
    p.positions = [float(v) for v in positions]
    p.velocities = [float(v) for v in velocities]
    p.accelerations = [float(v) for v in accelerations]
    sec = math.floor(t)
    p.time_from_start = Duration(sec=int(sec), nanosec=int(round((t - sec) * 1e9)) % 1_000_000_000)
    return p


def trajectories(rng: random.Random, *, large_points: int = 100_000) -> Iterator[tuple[str, JointTrajectory]]:
    """Malformed JointTrajectory messages, including one of ``large_points`` points."""
    def trajectory(points=None, names=AXES, stamp=None) -> JointTrajectory:
        msg = JointTrajectory()
        msg.header.stamp = stamp or _time(1, 0)
        msg.joint_names = list(names)
        msg.points = points if points is not None else [_point(0.002 * k) for k in range(10)]
        return msg

    yield "no points", trajectory(points=[])
    yield "no joint names", trajectory(names=())
    yield "wrong joint names", trajectory(names=("x", "y", "z"))
    yield "a duplicate joint name", trajectory(names=("x", "x", "psi"))
    for value in BAD_NUMBERS:
        for field_name in ("positions", "velocities", "accelerations"):
            points = [_point(0.002 * k) for k in range(10)]
            setattr(points[rng.randrange(10)], field_name, [0.0, value, 0.0])
            yield f"{field_name}={value}", trajectory(points=points)
    for n in (0, 2, 4):
        yield f"points of {n} positions", trajectory(points=[_point(0.002 * k, positions=[0.0] * n)
                                                             for k in range(10)])
    yield "duplicate time_from_start", trajectory(points=[_point(0.0) for _ in range(10)])
    yield "time_from_start going back", trajectory(points=[_point(0.002 * (10 - k)) for k in range(10)])
    yield "uneven knots", trajectory(points=[_point(0.002 * k * k) for k in range(10)])
    yield "start in the far past", trajectory(stamp=_time(0, 1), points=[_point(0.0, positions=(1e308, 0, 0))])
    yield "start in the far future", trajectory(stamp=_time(2**31 - 1, 0),
                                                points=[_point(0.002 * k, positions=(math.nan, 0, 0))
                                                        for k in range(3)])
    points = [_point(0.002 * k) for k in range(large_points)]
    points[-1].positions = [math.inf, 0.0, 0.0]
    yield f"{large_points} points", trajectory(points=points)


# -- paths (planner) and poses (calibration in external mode) -----------------------------------
def _pose(x: float, y: float, qz: float = 0.0, qw: float = 1.0, qx: float = 0.0) -> PoseStamped:
    p = PoseStamped()
    p.header.frame_id = "world"
    p.pose.position.x, p.pose.position.y = float(x), float(y)
    p.pose.orientation.x, p.pose.orientation.z, p.pose.orientation.w = float(qx), float(qz), float(qw)
    return p


def path_requests(rng: random.Random, *, large_poses: int = 10_000) -> Iterator[tuple[str, Path]]:
    """Malformed nav_msgs/Path requests, including one of ``large_poses`` poses."""
    def path(poses) -> Path:
        msg = Path()
        msg.header.frame_id = "world"
        msg.header.stamp = _far_stamp(rng)
        msg.poses = poses
        return msg

    yield "no poses", path([])
    for value in BAD_NUMBERS:
        yield f"x={value}", path([_pose(0.0, 0.0), _pose(value, 0.01)])
        yield f"y={value}", path([_pose(0.0, 0.0), _pose(0.01, value)])
        yield f"qz={value}", path([_pose(0.0, 0.0), _pose(0.01, 0.01, qz=value)])
    yield "zero quaternion", path([_pose(0.0, 0.0), _pose(0.01, 0.01, qz=0.0, qw=0.0)])
    yield "non-normalised quaternion", path([_pose(0.0, 0.0), _pose(0.01, 0.01, qz=3.0, qw=4.0)])
    yield "rotation out of the plane", path([_pose(0.0, 0.0), _pose(0.01, 0.01, qx=0.7071, qw=0.7071)])
    yield "outside the workspace", path([_pose(0.0, 0.0), _pose(5.0, 5.0)])
    yield f"{large_poses} poses", path([_pose(1e-3 * math.cos(k), 1e-3 * math.sin(k)) for k in range(large_poses)])


def poses(rng: random.Random) -> Iterator[tuple[str, PoseStamped]]:
    """Malformed PoseStamped messages (ground_truth/pose, read by the calibration in
    external mode, and by every report)."""
    for value in BAD_NUMBERS:
        msg = _pose(value, 0.0)
        msg.header.stamp = _far_stamp(rng)
        yield f"x={value}", msg
    for label, (qz, qw) in (("zero quaternion", (0.0, 0.0)), ("non-normalised quaternion", (3.0, 4.0))):
        msg = _pose(0.0, 0.0, qz=qz, qw=qw)
        msg.header.stamp = _far_stamp(rng)
        yield label, msg


def horizons(rng: random.Random) -> Iterator[tuple[str, Header]]:
    """lockstep/horizon messages the sim must not be held by: horizons going back for the
    nodes it waits for, and horizons of nodes it does not wait for."""
    for name in ("recorder_node", "calibration_node"):
        yield f"{name} going back", Header(stamp=_time(0, 1), frame_id=name)
    for name in ("", "someone_else", "r" * 10_000):
        yield f"node {name[:12]!r}", Header(stamp=_time(0, 0), frame_id=name)


# -- parameters ---------------------------------------------------------------------------------
def _value(kind: int, value) -> ParameterValue:
    v = ParameterValue(type=kind)
    attribute = {ParameterType.PARAMETER_BOOL: "bool_value", ParameterType.PARAMETER_INTEGER: "integer_value",
                 ParameterType.PARAMETER_DOUBLE: "double_value", ParameterType.PARAMETER_STRING: "string_value",
                 ParameterType.PARAMETER_BOOL_ARRAY: "bool_array_value",
                 ParameterType.PARAMETER_INTEGER_ARRAY: "integer_array_value",
                 ParameterType.PARAMETER_DOUBLE_ARRAY: "double_array_value",
                 ParameterType.PARAMETER_STRING_ARRAY: "string_array_value"}[kind]
    setattr(v, attribute, value)
    return v


def bad_parameter_values(descriptor: ParameterDescriptor,
                         current: ParameterValue) -> Iterator[tuple[str, ParameterValue]]:
    """Values a parameter must refuse: another type, and values outside its declared range.

    Only values that are invalid whatever the node's own rules are made: for a parameter
    without a declared range, NaN and inf (doubles) and empty or oversized arrays stand in
    for "out of range".
    """
    kind = current.type
    T = ParameterType
    wrong_types = {
        T.PARAMETER_BOOL: [(T.PARAMETER_STRING, "yes"), (T.PARAMETER_DOUBLE, 1.0)],
        T.PARAMETER_INTEGER: [(T.PARAMETER_STRING, "7"), (T.PARAMETER_DOUBLE_ARRAY, [1.0])],
        T.PARAMETER_DOUBLE: [(T.PARAMETER_STRING, "0.1"), (T.PARAMETER_BOOL, True),
                             (T.PARAMETER_DOUBLE_ARRAY, [0.1, 0.2])],
        T.PARAMETER_STRING: [(T.PARAMETER_DOUBLE, 1.0), (T.PARAMETER_STRING_ARRAY, ["a"])],
        T.PARAMETER_DOUBLE_ARRAY: [(T.PARAMETER_STRING, "[1, 2]"), (T.PARAMETER_BOOL_ARRAY, [True, False])],
        T.PARAMETER_INTEGER_ARRAY: [(T.PARAMETER_STRING, "1"), (T.PARAMETER_DOUBLE, 1.0)],
        T.PARAMETER_STRING_ARRAY: [(T.PARAMETER_DOUBLE, 1.0), (T.PARAMETER_STRING, "a")],
        T.PARAMETER_BOOL_ARRAY: [(T.PARAMETER_DOUBLE, 1.0)],
    }.get(kind, [])
    for other, value in wrong_types:
        yield f"type {other}", _value(other, value)
    if kind == T.PARAMETER_DOUBLE:
        for value in (math.nan, math.inf, -math.inf):
            yield f"{value}", _value(kind, value)
        for r in descriptor.floating_point_range:
            span = max(abs(r.to_value - r.from_value), 1.0)
            yield "below its range", _value(kind, r.from_value - span)
            yield "above its range", _value(kind, r.to_value + span)
    elif kind == T.PARAMETER_INTEGER:
        for r in descriptor.integer_range:
            yield "below its range", _value(kind, r.from_value - 1)
            yield "above its range", _value(kind, r.to_value + 1)
    elif kind == T.PARAMETER_DOUBLE_ARRAY:
        n = len(current.double_array_value)
        yield "an empty array", _value(kind, [])
        yield "a NaN entry", _value(kind, [math.nan] * max(n, 1))
        yield "an inf entry", _value(kind, [math.inf] * max(n, 1))
        yield "10000 entries", _value(kind, [0.0] * 10_000)


@dataclass
class FuzzCounts:
    """What a fuzzer sent, per input."""

    messages: Counter = field(default_factory=Counter)
    parameter_sets: Counter = field(default_factory=Counter)
    parameter_accepted: Counter = field(default_factory=Counter)
    parameter_unanswered: Counter = field(default_factory=Counter)
    service_calls: Counter = field(default_factory=Counter)
    accepted_details: list = field(default_factory=list)


#: Topic (relative to the namespace), message type, generator, and the node that reads it.
TOPIC_INPUTS: tuple[tuple[str, type, Callable, str], ...] = (
    ("joint_states", JointState, joint_states, "controller_node, calibration_node"),
    ("drive_commands", JointState, drive_commands, "sim_node"),
    ("effort_controller/commands", Float64MultiArray, effort_commands, "sim_node (free-run)"),
    ("trajectory", JointTrajectory, trajectories, "controller_node"),
    ("path_request", Path, path_requests, "planner_node"),
    ("ground_truth/pose", PoseStamped, poses, "calibration_node (external), reports"),
    ("lockstep/horizon", Header, horizons, "sim_node"),
)
#: Topics read with transient-local QoS: a volatile publisher would not be matched.
LATCHED_TOPICS = ("trajectory", "lockstep/horizon")
#: Services the suite offers (std_srvs/Trigger), called repeatedly during motion.
SERVICE_INPUTS = ("estop", "reset", "sim_node/reset")
#: Nodes whose parameters are fuzzed.
PARAMETER_NODES = ("sim_node", "controller_node", "planner_node", "calibration_node", "recorder_node")


class SuiteFuzzer:
    """Sends bounded bursts of malformed input to a running suite from a node of its own.

    Args:
        node: an rclpy node on the suite's domain (not one of the suite's nodes).
        seed: seed of the random choices (which entry gets the bad value, which stamp).
        large_points, large_poses: sizes of the very large trajectory and path messages.
    """

    def __init__(self, node, *, seed: int = 0, large_points: int = 100_000, large_poses: int = 10_000,
                 namespace: str = NAMESPACE):
        from rcl_interfaces.srv import DescribeParameters, ListParameters, SetParameters, SetParametersAtomically
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from std_srvs.srv import Trigger

        self.node = node
        self.rng = random.Random(seed)
        self.counts = FuzzCounts()
        self.large = {"large_points": large_points, "large_poses": large_poses}
        reliable = QoSProfile(depth=50, reliability=ReliabilityPolicy.RELIABLE)
        latched = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self._publishers = {topic: node.create_publisher(kind, f"{namespace}/{topic}",
                                                        latched if topic in LATCHED_TOPICS else reliable)
                            for topic, kind, _, _ in TOPIC_INPUTS}
        self._services = {name: node.create_client(Trigger, f"{namespace}/{name}") for name in SERVICE_INPUTS}
        self._trigger = Trigger
        from rcl_interfaces.srv import GetParameters
        self._param_clients = {
            name: {"list": node.create_client(ListParameters, f"{namespace}/{name}/list_parameters"),
                   "describe": node.create_client(DescribeParameters, f"{namespace}/{name}/describe_parameters"),
                   "get": node.create_client(GetParameters, f"{namespace}/{name}/get_parameters"),
                   "set": node.create_client(SetParameters, f"{namespace}/{name}/set_parameters"),
                   "atomic": node.create_client(SetParametersAtomically,
                                                f"{namespace}/{name}/set_parameters_atomically")}
            for name in PARAMETER_NODES}
        self._types = {"list": ListParameters, "describe": DescribeParameters, "get": GetParameters,
                       "set": SetParameters, "atomic": SetParametersAtomically}

    # -- messages ---------------------------------------------------------------------------
    def publish_burst(self, spin: Callable[[float], None], *, pause: float = 0.005) -> None:
        """Publish every malformed message of every topic once, spinning ``pause`` between."""
        sizes = {trajectories: {"large_points": self.large["large_points"]},
                 path_requests: {"large_poses": self.large["large_poses"]}}
        for topic, _, generator, _ in TOPIC_INPUTS:
            for _label, msg in generator(self.rng, **sizes.get(generator, {})):
                self._publishers[topic].publish(msg)
                self.counts.messages[topic] += 1
                spin(pause)

    # -- services ---------------------------------------------------------------------------
    def call_services(self, spin: Callable[[float], None], repeats: int = 3, timeout: float = 2.0) -> None:
        """Call every Trigger service ``repeats`` times in a row (answers are not awaited long)."""
        for name, client in self._services.items():
            if not client.service_is_ready():
                continue
            for _ in range(repeats):
                future = client.call_async(self._trigger.Request())
                self._wait(future, spin, timeout)
                self.counts.service_calls[name] += 1

    # -- parameters -------------------------------------------------------------------------
    def _call(self, node_name: str, which: str, request, spin, timeout: float = 5.0):
        client = self._param_clients[node_name][which]
        if not client.service_is_ready():
            return None
        future = client.call_async(request)
        return self._wait(future, spin, timeout)

    @staticmethod
    def _wait(future, spin, timeout: float):
        import time
        deadline = time.monotonic() + timeout
        while not future.done() and time.monotonic() < deadline:
            spin(0.01)
        return future.result() if future.done() else None

    def fuzz_parameters(self, node_name: str, spin: Callable[[float], None], *, batches: int = 5,
                        timeout: float = 20.0) -> None:
        """Every declared parameter of one node set to each bad value alone, then random
        batches of them atomically; anything accepted is recorded in ``counts``.

        The sets go out at once and their answers are collected together, so that fuzzing a
        node takes about as long as its slowest answer, not the sum of them all."""
        T = self._types
        listed = self._call(node_name, "list", T["list"].Request(), spin)
        if listed is None:
            return
        names = [n for n in listed.result.names if n != "use_sim_time"]
        described = self._call(node_name, "describe", T["describe"].Request(names=names), spin)
        if described is None:
            return
        # one get per name: a parameter declared without a value makes a whole get call fail
        gets = self._calls(node_name, "get", [T["get"].Request(names=[name]) for name in names], spin, timeout)
        candidates: list[tuple[str, ParameterMsg]] = []
        for name, descriptor, answer in zip(names, described.descriptors, gets):
            value = answer.values[0] if answer is not None and answer.values else ParameterValue(type=descriptor.type)
            candidates += [(f"{name} = {label}", ParameterMsg(name=name, value=bad))
                           for label, bad in bad_parameter_values(descriptor, value)]
        singles = self._calls(node_name, "set", [T["set"].Request(parameters=[p]) for _, p in candidates],
                              spin, timeout)
        batches_sent = [self.rng.sample(candidates, min(len(candidates), self.rng.randint(2, 6)))
                        for _ in range(batches if candidates else 0)]
        atomic = self._calls(node_name, "atomic", [T["atomic"].Request(parameters=[p for _, p in batch])
                                                   for batch in batches_sent], spin, timeout)
        labels = [label for label, _ in candidates] + [f"batch {[p.name for _, p in b]}" for b in batches_sent]
        for label, answer in zip(labels, singles + atomic):
            self.counts.parameter_sets[node_name] += 1
            if answer is None:
                self.counts.parameter_unanswered[node_name] += 1
            accepted = answer is not None and (answer.result.successful if hasattr(answer, "result")
                                               else bool(answer.results) and answer.results[0].successful)
            if accepted:
                self.counts.parameter_accepted[node_name] += 1
                self.counts.accepted_details.append(f"{node_name} {label}")

    #: Requests in flight at once: a service's request queue keeps 10 (the default QoS), and
    #: any beyond that would be lost unanswered.
    IN_FLIGHT = 8

    def _calls(self, node_name: str, which: str, requests: list, spin, timeout: float) -> list:
        """Send the requests, at most IN_FLIGHT at a time; their answers (None: none came)."""
        import time
        client = self._param_clients[node_name][which]
        if not client.service_is_ready():
            return [None] * len(requests)
        answers: list = [None] * len(requests)
        pending: dict[int, object] = {}
        nxt = 0
        deadline = time.monotonic() + timeout
        while (nxt < len(requests) or pending) and time.monotonic() < deadline:
            while nxt < len(requests) and len(pending) < self.IN_FLIGHT:
                pending[nxt] = client.call_async(requests[nxt])
                nxt += 1
            spin(0.005)
            for k in [k for k, f in pending.items() if f.done()]:
                answers[k] = pending.pop(k).result()
        return answers


# -- a whole run under fuzzing --------------------------------------------------------------------
@dataclass
class FuzzedRun:
    """What a fuzzed ``crosshead run`` did.

    Attributes:
        exit_code: the CLI's exit code.
        counts: what was sent, per input.
        diagnostics: per node status name, the last /diagnostics values seen (the nodes' own
            refused-input counters among them).
        silent_after: for each fuzzing step ("burst 1", "parameters of sim_node", ...), the
            node statuses that published nothing in the seconds after it, and "joint_states"
            if no state came: empty lists mean every node lived on and kept publishing.
        statuses: every node status name seen.
        not_taken: fuzzing steps the run ended before (its duration was too short for them).
        stderr: the CLI's error output.
        out: the run's output folder.
    """

    exit_code: int
    counts: FuzzCounts
    diagnostics: dict[str, dict[str, str]]
    silent_after: dict[str, list[str]]
    statuses: list[str]
    not_taken: list[str]
    stderr: str
    out: object


def run_fuzzed_suite(out, *, duration: float = 80.0, bursts: int = 3, seed: int = 0,
                     large_points: int = 100_000, large_poses: int = 10_000, extra_args=(),
                     timeout: float = 600.0, alive_within: float = 5.0) -> FuzzedRun:
    """Start ``crosshead run`` as processes, and while its loop runs fuzz every input: a burst
    of every malformed message and of service calls, the parameters of each node in turn,
    then ``bursts - 1`` more bursts. After each step, every node must publish a fresh /diagnostics status
    and joint_states must flow within ``alive_within`` s. Then wait for the run to end.

    Args:
        out: the run's output folder (must not hold a bag).
        duration: sim time of the run [s]: long enough for the fuzzing (about 20-30 s of
            wall time with the default sizes, while the loop runs at about 2x real time) to
            end before the run does; steps the run ended before or during are listed in
            ``not_taken``.
    """
    import os
    import subprocess
    import sys
    import time
    from pathlib import Path

    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.signals import SignalHandlerOptions

    from .launcher import private_domain_id

    out = Path(out)
    domain = private_domain_id()
    exe = Path(sys.executable).parent / "crosshead"
    cmd = ([str(exe)] if exe.exists() else [sys.executable, "-m", "crosshead_bringup.cli"])
    cmd += ["run", "--duration", str(duration), "--out", str(out), "--domain-id", str(domain), *extra_args]
    if not {"--laps", "--scenario"} & set(extra_args):
        cmd += ["--laps", "2"]      # the stadium's own two laps, then at rest: no repeats for the duration
    env = dict(os.environ)
    env.setdefault("AMENT_PREFIX_PATH", sys.prefix)
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
    context = Context()
    rclpy.init(context=context, domain_id=domain, signal_handler_options=SignalHandlerOptions.NO)
    node = rclpy.create_node("crosshead_fuzzer", context=context)
    executor = SingleThreadedExecutor(context=context)
    executor.add_node(node)
    seen: dict[str, tuple[float, dict[str, str]]] = {}
    last_state = {"t": -1.0}

    def on_diagnostics(msg):
        for status in msg.status:
            seen[status.name] = (time.monotonic(), {kv.key: kv.value for kv in status.values})

    node.create_subscription(DiagnosticArray, "/diagnostics", on_diagnostics, 50)
    node.create_subscription(JointState, f"{NAMESPACE}/joint_states",
                             lambda _msg: last_state.__setitem__("t", time.monotonic()), 50)

    def spin(seconds: float) -> None:
        end = time.monotonic() + seconds
        while True:
            executor.spin_once(timeout_sec=max(0.0, min(0.01, end - time.monotonic())))
            if time.monotonic() >= end:
                return

    silent_after: dict[str, list[str]] = {}
    skipped: list[str] = []

    def check_alive(step: str) -> None:
        """Which node statuses (and joint_states) stay silent for alive_within s after a step."""
        since = time.monotonic()
        while time.monotonic() < since + alive_within and proc.poll() is None:
            spin(0.05)
            if all(t > since for t, _ in seen.values()) and last_state["t"] > since:
                break
        silent = [name for name, (t, _) in seen.items() if t <= since]
        if last_state["t"] <= since:
            silent.append("joint_states")
        if silent and proc.poll() is not None:
            skipped.append(step)        # the run reached its end meanwhile: not a silent node
            return
        silent_after[step] = silent

    fuzzer = SuiteFuzzer(node, seed=seed, large_points=large_points, large_poses=large_poses)
    try:
        deadline = time.monotonic() + 120.0
        while (last_state["t"] < 0 or len(seen) < len(PARAMETER_NODES)) and time.monotonic() < deadline \
                and proc.poll() is None:
            spin(0.1)               # the loop runs and every node has reported once
        steps = [("burst 1", lambda: (fuzzer.publish_burst(spin), fuzzer.call_services(spin)))]
        steps += [(f"parameters of {name}", lambda name=name: fuzzer.fuzz_parameters(name, spin))
                  for name in PARAMETER_NODES]
        steps += [(f"burst {k + 1}", lambda: (fuzzer.publish_burst(spin), fuzzer.call_services(spin)))
                  for k in range(1, bursts)]
        for step, action in steps:
            if proc.poll() is not None:
                skipped.append(step)
                continue
            action()
            check_alive(step)
        _, err = proc.communicate(timeout=timeout)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        executor.shutdown()
        node.destroy_node()
        context.try_shutdown()
    return FuzzedRun(proc.returncode, fuzzer.counts, {name: values for name, (_, values) in seen.items()},
                     silent_after, sorted(seen), skipped, err, out)
