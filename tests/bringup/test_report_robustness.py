"""The report survives bad bags: malformed messages are skipped and counted, unfinished bags
are read up to their last complete chunk, and partial reports say so.

Bags are written with the suite's BagWriter directly (no ROS graph); messages are encoded
with rosbags' CDR serializer. What is checked against what:
- a bag holding a short valid run plus malformed messages of every topic the report reads
  gives exactly the figures of the same bag without them, and report.json counts every
  skipped message by topic and reason;
- NaN readings in joint_states (encoder dropout) are kept: the kinematic floor comes from
  the other readings, as if those were never there;
- an unfinished bag (a copy taken while the writer had an open chunk, which is what a hard
  kill leaves) gives the report of a complete bag holding the messages of its complete
  chunks, marked partial, and the bag is not modified;
- the ROS-free message readers, fed random field contents (hypothesis), return a value or
  raise crosshead_ros's InputError (whose reason is the skip's key), nothing else.
"""

import hashlib
import json
import shutil
import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

REPO = Path(__file__).resolve().parents[2]
PACKAGE_DIR = REPO / 'ros_ws' / 'src' / 'crosshead_bringup'
if str(PACKAGE_DIR) not in sys.path:
    sys.path.insert(0, str(PACKAGE_DIR))

from crosshead_bringup import bag_data, bag_recover, cli  # noqa: E402
from crosshead_bringup.bag_writer import BagWriter, OfferedQos  # noqa: E402
from crosshead_bringup.report import write_report  # noqa: E402
from crosshead_ros.conversions import MAX_TRAJECTORY_POINTS  # noqa: E402
from crosshead_ros.errors import InputError  # noqa: E402

NS = '/crosshead'
PERIOD = 0.002
STEPS = 60
START = 1.0
DRIVES = ['drive_1', 'drive_2', 'drive_3', 'drive_4']
DESIGN_KEYS = {
    'tracking': ['e_xy_max_mm', 'e_xy_rms_mm', 'e_psi_max_mrad', 'e_psi_rms_mrad',
                 'kinematic_floor_mm'],
    'torque': ['peak_Nm', 'internal_rms_Nm', 'saturated_fraction', 'tv_per_s'],
    'loop': ['rtf', 'controller_step_us_p50', 'controller_step_us_p99', 'missed_steps'],
    'calibration': ['converged', 'param_rms_um_before', 'param_rms_um_after',
                    'fk_err_um_before', 'fk_err_um_after', 'accuracy_ratio'],
}
TYPES = {
    'joint_states': 'sensor_msgs/msg/JointState',
    'drive_commands': 'sensor_msgs/msg/JointState',
    'ground_truth/pose': 'geometry_msgs/msg/PoseStamped',
    'estimated_pose': 'geometry_msgs/msg/PoseStamped',
    'trajectory': 'trajectory_msgs/msg/JointTrajectory',
    'calibration/estimate': 'std_msgs/msg/Float64MultiArray',
    '/diagnostics': 'diagnostic_msgs/msg/DiagnosticArray',
    '/clock': 'rosgraph_msgs/msg/Clock',
}


# ----------------------------------------------------------------- building messages

@pytest.fixture(scope='module')
def store():
    from rosbags.typesys import Stores, get_typestore
    return get_typestore(Stores.ROS2_JAZZY)


class Messages:
    """rosbags message objects of the suite's types, serialized to exact CDR."""

    def __init__(self, store):
        self.store = store
        self.T = store.types

    def cdr(self, msg) -> bytes:
        return bytes(self.store.serialize_cdr(msg, msg.__msgtype__))

    def time(self, t=None, *, sec=None, nanosec=None):
        if t is not None:
            sec, nanosec = int(np.floor(t)), int(round((t - np.floor(t)) * 1e9))
        return self.T['builtin_interfaces/msg/Time'](sec=sec, nanosec=nanosec)

    def header(self, t=None, **stamp):
        return self.T['std_msgs/msg/Header'](stamp=self.time(t, **stamp), frame_id='world')

    def joint_state(self, t, position, *, names=DRIVES, velocity=(), effort=(), **stamp):
        return self.T['sensor_msgs/msg/JointState'](
            header=self.header(t, **stamp), name=list(names),
            position=np.asarray(position, dtype=float), velocity=np.asarray(velocity, float),
            effort=np.asarray(effort, dtype=float))

    def pose(self, t, x, y, psi, *, quaternion=None):
        T = self.T
        qx, qy, qz, qw = quaternion if quaternion is not None else (0.0, 0.0, np.sin(psi / 2),
                                                                     np.cos(psi / 2))
        return T['geometry_msgs/msg/PoseStamped'](
            header=self.header(t), pose=T['geometry_msgs/msg/Pose'](
                position=T['geometry_msgs/msg/Point'](x=x, y=y, z=0.0),
                orientation=T['geometry_msgs/msg/Quaternion'](x=qx, y=qy, z=qz, w=qw)))

    def trajectory(self, t, positions, *, names=('x', 'y', 'psi'), times=None, velocities=None,
                   accelerations=None):
        T = self.T
        positions = np.asarray(positions, dtype=float)
        count = len(positions)
        times = np.arange(count) * PERIOD if times is None else times
        points = []
        for k in range(count):
            tfs = times[k]
            points.append(T['trajectory_msgs/msg/JointTrajectoryPoint'](
                positions=positions[k],
                velocities=np.zeros(3) if velocities is None else np.asarray(velocities[k], float),
                accelerations=(np.zeros(3) if accelerations is None
                               else np.asarray(accelerations[k], float)),
                effort=np.zeros(0),
                time_from_start=T['builtin_interfaces/msg/Duration'](
                    sec=int(np.floor(tfs)), nanosec=int(round((tfs - np.floor(tfs)) * 1e9)))))
        return T['trajectory_msgs/msg/JointTrajectory'](header=self.header(t),
                                                        joint_names=list(names), points=points)

    def float_array(self, values):
        T = self.T
        return T['std_msgs/msg/Float64MultiArray'](
            layout=T['std_msgs/msg/MultiArrayLayout'](dim=[], data_offset=0),
            data=np.asarray(values, dtype=float))

    def diagnostics(self, t, name, values):
        T = self.T
        status = T['diagnostic_msgs/msg/DiagnosticStatus'](
            level=0, name=name, message='ok', hardware_id='',
            values=[T['diagnostic_msgs/msg/KeyValue'](key=k, value=v) for k, v in values.items()])
        return T['diagnostic_msgs/msg/DiagnosticArray'](header=self.header(t), status=[status])

    def string(self, text):
        return self.T['std_msgs/msg/String'](data=text)

    def clock(self, t):
        return self.T['rosgraph_msgs/msg/Clock'](clock=self.time(t))


def valid_run(m: Messages):
    """A short run: [(topic, cdr)] in the order a recorder would receive it."""
    from crosshead_model.geometry import load_robot
    from crosshead_model.kinematics import drive_angles

    geometry = load_robot().geometry
    stamps = START + PERIOD * np.arange(STEPS)
    s = np.linspace(0.0, 1.0, STEPS)
    reference = np.column_stack([0.01 * s, -0.005 * s, 0.02 * s])
    truth = reference + np.column_stack([2e-5 * np.sin(9 * s), 1e-5 * s, 1e-4 * s])
    out = [(f'{NS}/trajectory', m.cdr(m.trajectory(START, reference)))]
    for k, t in enumerate(stamps):
        # readings a little off the truth, so that the kinematic floor is not zero
        angles = drive_angles(geometry, truth[k]) + 1e-4 * np.array([1.0, -0.5, 0.25, 0.8])
        out.append(('/clock', m.cdr(m.clock(t))))
        out.append((f'{NS}/joint_states', m.cdr(m.joint_state(
            t, angles, velocity=[0.1, 0.2, 0.3, 0.4], effort=[1.0, -1.0, 0.5, -0.5]))))
        out.append((f'{NS}/ground_truth/pose', m.cdr(m.pose(t, *truth[k]))))
        out.append((f'{NS}/drive_commands', m.cdr(m.joint_state(
            t, [], effort=[1.0 + s[k], -1.0, 0.5 * s[k], -0.5], names=DRIVES[::-1]))))
    out.append((f'{NS}/calibration/estimate', m.cdr(m.float_array(np.linspace(0, 1, 56)))))
    out.append(('/diagnostics', m.cdr(m.diagnostics(stamps[-1], '/crosshead/sim_node: loop',
                                                    {'rtf': '0.8', 'republishes': '2'}))))
    out.append(('/diagnostics', m.cdr(m.diagnostics(
        stamps[-1], '/crosshead/controller_node: step',
        {'compute_us_p50': '250', 'compute_us_p99': '480'}))))
    return out


def malformed_run(m: Messages):
    """Malformed messages of every topic the report reads: [(topic, cdr)] and the counts
    report.json must show, {topic: {reason: count}}."""
    t = START + PERIOD * 7
    good = [0.1, 0.2, 0.3, 0.4]
    garbage = b'\x00\x01\x00\x00\xff\xff\xff\x7f\x01'
    reference = np.zeros((5, 3))
    bad_stamp_trajectory = m.trajectory(t, reference)
    bad_stamp_trajectory.header.stamp.nanosec = 1_500_000_000
    bad_stamp_diagnostics = m.diagnostics(t, 'x', {})
    bad_stamp_diagnostics.header.stamp.nanosec = 4_000_000_000
    items = {
        'joint_states': [
            (m.joint_state(t, good, names=['a', 'b', 'c', 'd']), 'wrong_names'),
            (m.joint_state(t, good, names=['drive_1', 'drive_1', 'drive_3', 'drive_4']),
             'wrong_names'),
            (m.joint_state(t, good, names=DRIVES[:3] + ['drive_5']), 'wrong_names'),
            (m.joint_state(t, good[:3]), 'wrong_length'),
            (m.joint_state(t, [0.1, np.inf, 0.3, 0.4]), 'not_finite'),
            (m.joint_state(t, [0.1, -1e308, 0.3, 0.4]), 'out_of_range'),
            (m.joint_state(t, good, velocity=[1.0, 2.0]), 'wrong_length'),
            (m.joint_state(None, good, sec=1, nanosec=2_000_000_000), 'bad_stamp'),
            (garbage, 'undecodable'),
        ],
        'drive_commands': [
            (m.joint_state(t, [], effort=[np.nan, 0.0, 0.0, 0.0]), 'not_finite'),
            (m.joint_state(t, [], effort=[1e308, -np.inf, 0.0, 0.0]), 'not_finite'),
            (m.joint_state(t, [], effort=[1e308, 0.0, 0.0, 0.0]), 'out_of_range'),
            (m.joint_state(t, [], effort=[0.0] * 5), 'wrong_length'),
            (m.joint_state(t, [], effort=[0.0] * 4, names=['x', 'y', 'psi', 'q']),
             'wrong_names'),
        ],
        'ground_truth/pose': [
            (m.pose(t, np.nan, 0.0, 0.0), 'not_finite'),
            (m.pose(t, 0.0, np.inf, 0.0), 'not_finite'),
            (m.pose(t, 0.0, 0.0, 0.0, quaternion=(0.0, 0.0, 0.0, 0.0)), 'bad_orientation'),
            (m.pose(t, 0.0, 0.0, 0.0, quaternion=(0.0, 0.0, 2.0, 2.0)), 'bad_orientation'),
            (m.pose(t, 0.0, 0.0, 0.0, quaternion=(0.1, 0.0, 0.0, 0.995)), 'bad_orientation'),
            (m.pose(t, 0.0, 0.0, 0.0, quaternion=(0.0, 0.0, np.nan, 1.0)), 'not_finite'),
            (m.pose(t, 1e308, 0.0, 0.0), 'out_of_range'),
        ],
        'estimated_pose': [  # recorded as another type by someone else's publisher
            (m.string('hello'), 'wrong_type'),
            (m.string('world'), 'wrong_type'),
        ],
        'trajectory': [
            (m.trajectory(t, reference, names=[]), 'wrong_names'),
            (m.trajectory(t, reference, names=['x', 'y', 'z']), 'wrong_names'),
            (m.trajectory(t, np.zeros((0, 3))), 'no_points'),
            (m.trajectory(t, reference, times=[0.0, 0.002, 0.004, 0.009, 0.011]),
             'uneven_knots'),
            (m.trajectory(t, reference, times=[0.0, 0.002, 0.002, 0.004, 0.006]),
             'bad_times'),
            (m.trajectory(t, [[0.0, 0.0, np.nan]] * 5), 'not_finite'),
            (m.trajectory(t, [[1e308, 0.0, 0.0]] * 5), 'out_of_range'),
            (m.trajectory(t, reference, velocities=[[0.0, 0.0]] * 5), 'wrong_length'),
            (bad_stamp_trajectory, 'bad_stamp'),
            (garbage, 'undecodable'),
        ],
        'calibration/estimate': [
            (m.float_array(np.zeros(55)), 'wrong_length'),
            (m.float_array(np.full(56, np.nan)), 'not_finite'),
            (m.float_array(np.zeros(5000)), 'too_large'),
        ],
        '/diagnostics': [
            (garbage, 'undecodable'),
            (bad_stamp_diagnostics, 'bad_stamp'),
        ],
    }
    messages, expected = [], {}
    for topic, cases in items.items():
        name = topic if topic.startswith('/') else f'{NS}/{topic}'
        for msg, reason in cases:
            messages.append((name, msg if isinstance(msg, bytes) else m.cdr(msg)))
            counts = expected.setdefault(name, {})
            counts[reason] = counts.get(reason, 0) + 1
    return messages, expected


def write_bag(bag_dir, messages, m: Messages, *, types=None, chunk_size=1 << 20):
    """A closed bag of [(topic, cdr)], log times 1 ms apart; returns the bag directory."""
    writer = BagWriter(bag_dir, chunk_size=chunk_size)
    register(writer, messages, types)
    for k, (topic, data) in enumerate(messages):
        assert writer.write(topic, data, 10**15 + k * 1_000_000)
    writer.close()
    return Path(bag_dir)


def register(writer, messages, types=None):
    types = {**{(n if n.startswith('/') else f'{NS}/{n}'): t for n, t in TYPES.items()},
             **(types or {})}
    for topic in dict.fromkeys(topic for topic, _ in messages):
        writer.add_topic(topic, types[topic], [OfferedQos(history='keep_last', depth=10)])


def report_json(bag_dir, out_dir, **kwargs):
    write_report(bag_dir, out_dir, figures=False, **kwargs)
    return json.loads((Path(out_dir) / 'report.json').read_text())


def figures_of(report):
    return {section: report[section] for section in ('tracking', 'torque', 'loop',
                                                     'calibration', 'duration_s')}


def tree_digest(path):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(Path(path).rglob('*')) if p.is_file()}


@pytest.fixture(scope='module')
def messages(store):
    return Messages(store)


@pytest.fixture(scope='module')
def clean_report(messages, tmp_path_factory):
    root = tmp_path_factory.mktemp('clean')
    bag = write_bag(root / 'bag', valid_run(messages), messages)
    return report_json(bag, root)


# ------------------------------------------------------------------------ reports

def test_malformed_messages_are_skipped_counted_and_the_report_is_written(
        messages, clean_report, tmp_path, monkeypatch):
    monkeypatch.setattr(bag_data, 'MAX_MESSAGE_BYTES', 20_000)  # makes 'too large' cheap
    bad, expected = malformed_run(messages)
    valid = valid_run(messages)
    # malformed messages interleaved with the valid ones, as a foreign publisher's would be
    mixed = valid[:40] + bad[: len(bad) // 2] + valid[40:] + bad[len(bad) // 2:]
    bag = write_bag(tmp_path / 'bag', mixed, messages,
                    types={f'{NS}/estimated_pose': 'std_msgs/msg/String'})
    report = report_json(bag, tmp_path)
    assert report['skipped_messages'] == {
        'total': sum(sum(c.values()) for c in expected.values()),
        'by_topic': {topic: dict(sorted(c.items())) for topic, c in sorted(expected.items())}}
    # exactly the figures of the valid messages alone
    assert figures_of(report) == figures_of(clean_report)
    assert report['tracking']['kinematic_floor_mm'] > 0.01
    assert report['loop']['missed_steps'] == 2 and report['loop']['rtf'] == 0.8
    assert report['partial'] is False and report['partial_reason'] is None
    assert report['bag_complete'] is True
    for section, keys in DESIGN_KEYS.items():
        assert set(keys) <= set(report[section]), section
    assert report['topics'][f'{NS}/trajectory'] == 1 + sum(expected[f'{NS}/trajectory'].values())


def test_report_command_names_what_it_skipped(messages, tmp_path, capsys):
    bad, _ = malformed_run(messages)
    bag = write_bag(tmp_path / 'bag', valid_run(messages) + bad[:3], messages)
    assert cli.main(['report', str(bag), '--out', str(tmp_path / 'out')]) == 0
    captured = capsys.readouterr()
    assert f'skipped 3 malformed message(s): {NS}/joint_states 3' in captured.err
    assert 'skipped   3 malformed message(s)' in captured.out


def test_nan_readings_are_no_reading_and_the_floor_comes_from_the_others(messages, tmp_path):
    valid = valid_run(messages)
    dropout_steps = {10, 11, 30}
    with_nan, without = [], []
    step = -1
    for topic, data in valid:
        if topic == f'{NS}/joint_states':
            step += 1
            if step in dropout_steps:
                msg = messages.store.deserialize_cdr(data, 'sensor_msgs/msg/JointState')
                position, velocity = msg.position.copy(), msg.velocity.copy()
                position[step % 4] = np.nan
                velocity[(step + 1) % 4] = np.nan
                msg = messages.joint_state(None, position, velocity=velocity,
                                           effort=msg.effort, sec=msg.header.stamp.sec,
                                           nanosec=msg.header.stamp.nanosec)
                with_nan.append((topic, messages.cdr(msg)))
                continue
        with_nan.append((topic, data))
        without.append((topic, data))
    report = report_json(write_bag(tmp_path / 'nan', with_nan, messages), tmp_path / 'a')
    reference = report_json(write_bag(tmp_path / 'absent', without, messages), tmp_path / 'b')
    assert report['skipped_messages']['total'] == 0  # NaN readings are valid messages
    tracking, plain = report['tracking'], reference['tracking']
    assert np.isfinite(tracking['kinematic_floor_mm'])
    # tracking as without those steps; the floor of every encoder leaves them out, the floor
    # of the encoders in use has the pose of the three that read there
    floors = {k for k in tracking if k.startswith('kinematic_floor_') and 'healthy' not in k}
    assert {k: v for k, v in tracking.items() if k not in floors} == \
        {k: v for k, v in plain.items() if k not in floors}
    assert tracking['kinematic_floor_healthy_mm'] == plain['kinematic_floor_mm']
    assert tracking['kinematic_floor_mm'] >= plain['kinematic_floor_mm']
    assert report['topics'][f'{NS}/joint_states'] == STEPS


def test_unfinished_bag_is_reported_from_its_complete_chunks_and_left_alone(
        messages, tmp_path, capsys):
    valid = valid_run(messages)
    writer = BagWriter(tmp_path / 'live', chunk_size=6000)
    register(writer, valid)
    for k, (topic, data) in enumerate(valid):
        assert writer.write(topic, data, 10**15 + k * 1_000_000)
        if k == 200:
            # what a hard kill leaves: the open chunk is in the writer's memory only
            shutil.copytree(tmp_path / 'live', tmp_path / 'unfinished' / 'live')
    writer.close()
    bag = tmp_path / 'unfinished' / 'live'
    assert not bag_recover.inspect_bag(bag).complete
    kept = sum(1 for record in bag_recover.RecordScan(bag / 'live_0.mcap')
               if type(record).__name__ == 'Message')
    assert 0 < kept < 201
    before = tree_digest(bag)

    out = tmp_path / 'report'
    assert cli.main(['report', str(bag), '--out', str(out)]) == 0
    captured = capsys.readouterr()
    notes = [line for line in captured.err.splitlines() if 'unfinished' in line]
    assert len(notes) == 1 and f'reading the {kept} message(s) of its complete chunks' in notes[0]
    report = json.loads((out / 'report.json').read_text())
    assert report['partial'] is True and 'unfinished' in report['partial_reason']
    assert report['bag_complete'] is False
    assert tree_digest(bag) == before, 'the report modified the bag'
    # the same figures as a complete bag of the messages in its complete chunks
    reference = report_json(write_bag(tmp_path / 'prefix', valid[:kept], messages),
                            tmp_path / 'prefix_report')
    assert figures_of(report) == figures_of(reference)
    assert '  partial   bag unfinished' in captured.out

    # the caller's reason (the recorder died) is kept beside the bag's own
    both = report_json(bag, tmp_path / 'both', partial_reason='recorder_node died at 0.4 s')
    assert both['partial_reason'].startswith('recorder_node died at 0.4 s; bag unfinished')


def test_a_report_can_be_marked_partial(messages, tmp_path):
    bag = write_bag(tmp_path / 'bag', valid_run(messages), messages)
    report = report_json(bag, tmp_path, partial_reason='recorder_node exited with -9')
    assert report['partial'] is True
    assert report['partial_reason'] == 'recorder_node exited with -9'


def test_report_of_garbage_fails_with_a_reason(tmp_path, capsys):
    (tmp_path / 'bag').mkdir()
    (tmp_path / 'bag' / 'bag_0.mcap').write_bytes(b'not an mcap file at all')
    assert cli.main(['report', str(tmp_path / 'bag')]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and 'is not an MCAP file' in err


# ------------------------------------------------------------- readers, properties

def mostly(usual, other, odds=4):
    """``usual`` about odds times in odds + 1, else ``other`` (so valid messages come up)."""
    return st.integers(0, odds).flatmap(lambda i: other if i == 0 else usual)


numbers = mostly(st.one_of(st.floats(allow_infinity=False),
                           st.sampled_from([1e308, -1e308, 0.0, -0.0, np.nan])),
                 st.one_of(st.floats(), st.integers(-10**20, 10**20),
                           st.sampled_from([np.inf, -np.inf])), odds=8)
junk = st.one_of(st.none(), st.text(max_size=3), st.binary(max_size=3), st.booleans(),
                 st.lists(st.text(max_size=2), max_size=2), st.dictionaries(st.text(), st.text()))
arrays = st.one_of(st.lists(numbers, max_size=6), st.lists(st.one_of(numbers, junk), max_size=5),
                   junk)


def sized(*sizes):
    """Mostly arrays of the expected sizes (so that valid messages come up), else anything."""
    return mostly(st.one_of(*(st.lists(numbers, min_size=n, max_size=n) for n in sizes)), arrays)


drive_names = mostly(st.permutations(DRIVES), st.one_of(
    st.lists(st.sampled_from(DRIVES + ['drive_5', '', 'x']), max_size=6), junk))
axis_names = mostly(st.permutations(['x', 'y', 'psi']), st.one_of(
    st.lists(st.sampled_from(['x', 'y', 'psi', 'z', '']), max_size=4), junk))
integers = st.one_of(st.integers(-2**70, 2**70), st.integers(0, 2_000_000_000), numbers, junk)


def stamps():
    return mostly(st.builds(SimpleNamespace, sec=st.integers(0, 10**6),
                            nanosec=st.integers(0, 999_999_999)),
                  st.builds(SimpleNamespace, sec=integers, nanosec=integers), odds=8)


def headers():
    return st.builds(SimpleNamespace, stamp=stamps())


def poses():
    point = st.builds(SimpleNamespace, x=numbers, y=numbers, z=numbers)
    quaternion = st.builds(SimpleNamespace, x=numbers, y=numbers, z=numbers, w=numbers)
    return st.builds(SimpleNamespace, header=headers(),
                     pose=st.builds(SimpleNamespace, position=point, orientation=quaternion))


def joint_states():
    return st.builds(SimpleNamespace, header=headers(), name=drive_names, position=sized(4),
                     velocity=sized(0, 4), effort=sized(0, 4))


def trajectories():
    point = st.builds(SimpleNamespace, positions=sized(3), velocities=sized(3),
                      accelerations=sized(3), time_from_start=stamps())
    regular = st.integers(1, 6).map(lambda n: [SimpleNamespace(
        positions=[0.1 * k, 0.0, 0.0], velocities=[0.0] * 3, accelerations=[0.0] * 3,
        time_from_start=SimpleNamespace(sec=0, nanosec=2_000_000 * k)) for k in range(n)])
    return st.builds(SimpleNamespace, header=headers(), joint_names=axis_names,
                     points=st.one_of(regular, st.lists(point, max_size=4), junk))


def diagnostic_arrays():
    key_value = st.builds(SimpleNamespace, key=st.one_of(st.text(max_size=4), junk),
                          value=st.one_of(st.text(max_size=4), junk))
    status = st.builds(SimpleNamespace, name=st.one_of(st.text(max_size=4), junk),
                       values=st.one_of(st.lists(key_value, max_size=3), junk))
    return st.builds(SimpleNamespace, header=headers(),
                     status=st.one_of(st.lists(status, max_size=3), junk))


def float_arrays():
    return st.builds(SimpleNamespace, data=sized(56))


#: Every reason a reader may give: crosshead_ros.conversions' codes and the bag reader's own.
REASONS = {'wrong_names', 'wrong_length', 'not_finite', 'out_of_range', 'bad_stamp', 'bad_orientation',
           'no_points', 'too_many_points', 'bad_times', 'uneven_knots', 'bad_trajectory', 'bad_field'}

READERS = {
    f'{NS}/joint_states': (bag_data.joint_state_reading, joint_states),
    f'{NS}/drive_commands': (bag_data.drive_command, joint_states),
    f'{NS}/ground_truth/pose': (bag_data.pose_reading, poses),
    f'{NS}/estimated_pose': (bag_data.pose_reading, poses),
    f'{NS}/trajectory': (bag_data.trajectory_from_message, trajectories),
    f'{NS}/calibration/estimate': (bag_data.calibration_estimate, float_arrays),
    '/diagnostics': (bag_data.diagnostic_statuses, diagnostic_arrays),
}


def check_value(topic, value):
    """What a reader returns is what the report can use."""
    if topic.endswith('joint_states'):
        t, position, velocity, effort = value
        assert np.isfinite(t)
        for array in (position, velocity, effort):
            assert array.shape == (4,) and not np.any(np.isinf(array))
    elif topic.endswith('drive_commands'):
        assert value[1].shape == (4,) and np.all(np.isfinite(value[1]))
    elif topic.endswith('pose'):
        assert np.isfinite(value[0]) and value[1].shape == (3,)
        assert np.all(np.isfinite(value[1]))
    elif topic.endswith('trajectory'):
        assert value.positions.shape[1] == 3 and np.isfinite(value.start_time)
    elif topic.endswith('estimate'):
        assert value.shape == (56,) and np.all(np.isfinite(value))
    else:
        assert all(isinstance(name, str) for _, name, _ in value)


@pytest.mark.parametrize('topic', sorted(READERS))
@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_readers_return_a_value_or_a_counted_skip(topic, data):
    reader, strategy = READERS[topic]
    msg = data.draw(strategy())
    try:
        value = reader(msg)
    except InputError as exc:
        assert exc.reason in REASONS, exc.reason
    else:
        check_value(topic, value)
    series = bag_data.SuiteSeriesReader(NS)
    used = series.add(topic, msg, 5)
    assert series.skipped.total == (0 if used else 1)


def test_valid_messages_of_every_kind_are_read(messages):
    m = messages
    t, position, velocity, effort = bag_data.joint_state_reading(m.joint_state(
        2.5, [4.0, np.nan, 2.0, 1.0], names=DRIVES[::-1], velocity=[np.nan] * 4))
    assert t == 2.5 and position[0] == 1.0 and np.isnan(position[2])
    assert np.all(np.isnan(velocity)) and np.all(np.isnan(effort))  # empty effort: no reading
    _, pose = bag_data.pose_reading(m.pose(1.0, 0.1, -0.2, np.pi / 2))
    assert pose == pytest.approx([0.1, -0.2, np.pi / 2])
    # a quaternion the nodes refuse (not normalised) is refused here too
    with pytest.raises(InputError, match='must be a unit quaternion') as refused:
        bag_data.pose_reading(m.pose(1.0, 0.1, -0.2, 0.0, quaternion=(0.0, 0.0, 2.0, 2.0)))
    assert refused.value.reason == 'bad_orientation'
    trajectory = bag_data.trajectory_from_message(m.trajectory(
        3.0, [[1.0, 2.0, 3.0], [1.5, 2.5, 3.5]], names=['psi', 'x', 'y']))
    assert trajectory.positions[0].tolist() == [2.0, 3.0, 1.0]  # reordered to x, y, psi
    assert trajectory.start_time == 3.0 and trajectory.knot_period == pytest.approx(PERIOD)


def test_a_huge_trajectory_is_read_or_refused_in_bounded_time():
    def message(count):
        points = [SimpleNamespace(positions=[0.0, 0.0, 0.0], velocities=[0.0, 0.0, 0.0],
                                  accelerations=[0.0, 0.0, 0.0],
                                  time_from_start=SimpleNamespace(sec=k // 500,
                                                                  nanosec=(k % 500) * 2_000_000))
                  for k in range(count)]
        return SimpleNamespace(header=SimpleNamespace(stamp=SimpleNamespace(sec=1, nanosec=0)),
                               joint_names=['x', 'y', 'psi'], points=points)

    assert bag_data.trajectory_from_message(message(100_000)).num_knots == 100_000
    with pytest.raises(InputError, match=f'{MAX_TRAJECTORY_POINTS + 1} points, more than the limit of '
                                         f'{MAX_TRAJECTORY_POINTS}') as refused:
        bag_data.trajectory_from_message(message(MAX_TRAJECTORY_POINTS + 1))
    assert refused.value.reason == 'too_many_points'
