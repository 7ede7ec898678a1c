"""The recorder and its bag: real publishers, a real recording, two independent readers.

What is checked against what:
- the ros2msg schemas against rosbags' own parser and type store (field layout) and the
  type hashes against rosbags' RIHS01 computation;
- the bag against ``rosbags.highlevel.AnyReader`` (metadata.yaml + MCAP) and
  ``mcap_ros2`` (MCAP alone): every message of every topic must decode to what the
  publishers sent, counts must match, the offered QoS must parse;
- the recorder as its own process: SIGINT closes the bag cleanly (exit 0); SIGKILL leaves a
  provisional metadata.yaml and every complete chunk readable.
"""

import array
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

REPO = Path(__file__).resolve().parents[2]
PACKAGE_DIR = REPO / 'ros_ws' / 'src' / 'crosshead_bringup'
if str(PACKAGE_DIR) not in sys.path:
    sys.path.insert(0, str(PACKAGE_DIR))

import ros_helpers  # noqa: E402

from crosshead_bringup import bag_writer, message_definitions  # noqa: E402

# Domain ids 80-89 belong to the recorder and player tests.
DOMAIN_IN_PROCESS = 80
DOMAIN_REFUSE = 81
DOMAIN_SIGINT = 82
DOMAIN_SIGKILL = 83
DOMAIN_LATE_PUBLISHER = 84
DOMAIN_SIGTERM = 89

SUITE_TYPES = [
    'sensor_msgs/msg/JointState',
    'rosgraph_msgs/msg/Clock',
    'trajectory_msgs/msg/JointTrajectory',
    'diagnostic_msgs/msg/DiagnosticArray',
    'visualization_msgs/msg/MarkerArray',
    'std_msgs/msg/Float64MultiArray',
    'geometry_msgs/msg/PoseStamped',
    'nav_msgs/msg/Path',
]


# ----------------------------------------------------------------------------- helpers

def plain(value):
    """An rclpy message (or field value) as nested dicts and lists of Python scalars."""
    if hasattr(value, 'get_fields_and_field_types'):
        # A single 'byte' (octet) field is a 1-byte bytes object in rclpy, an int elsewhere.
        return {name: (getattr(value, name)[0] if kind == 'octet' else plain(getattr(value, name)))
                for name, kind in value.get_fields_and_field_types().items()}
    if isinstance(value, (list, tuple, array.array, np.ndarray)):
        return [plain(item) for item in value]
    if isinstance(value, (bytes, bytearray)):
        return list(value)
    if isinstance(value, np.generic):
        return value.item()
    return value


def plain_decoded(decoded, template):
    """A message decoded by rosbags or mcap_ros2 in the form of plain(template).

    The field names come from the rclpy message the test sent, the values only from the
    decoded object, so any field the bag got wrong shows as a difference.
    """
    if hasattr(template, 'get_fields_and_field_types'):
        return {name: plain_decoded(getattr(decoded, name), getattr(template, name))
                for name in template.get_fields_and_field_types()}
    if isinstance(template, (list, tuple, array.array, np.ndarray)):
        items = list(decoded)
        if len(items) != len(template):
            return ('length', len(items))
        return [plain_decoded(item, sub) for item, sub in zip(items, template)]
    if isinstance(decoded, (bytes, bytearray)):
        return list(decoded)
    if isinstance(decoded, np.generic):
        return decoded.item()
    return decoded


def stamp(msg, seconds, nanoseconds):
    msg.sec = seconds
    msg.nanosec = nanoseconds
    return msg


def make_suite_messages(count):
    """Messages of every suite type with distinct values, keyed by relative topic name.

    Returns:
        {topic: (msg_type, qos, [messages])}; 'trajectory' has one message (latched).
    """
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from geometry_msgs.msg import Point, Pose, PoseStamped, Quaternion
    from nav_msgs.msg import Path as PathMsg
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_msgs.msg import ColorRGBA, Float64MultiArray, MultiArrayDimension
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint
    from visualization_msgs.msg import Marker, MarkerArray
    from builtin_interfaces.msg import Duration

    reliable = QoSProfile(depth=50)
    best_effort = QoSProfile(depth=50, reliability=ReliabilityPolicy.BEST_EFFORT)
    latched = QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)

    joint_states, clocks, diagnostics, markers, estimates, poses, paths = [], [], [], [], [], [], []
    for k in range(count):
        t = 100 + k
        js = JointState(name=[f'drive_{i}' for i in range(1, 5)],
                        position=[0.1 * k + i for i in range(4)],
                        velocity=[-0.5 * k, 0.0, 1e-9 * k, 3.0],
                        effort=[float(k), -float(k), 0.25, -0.25])
        stamp(js.header.stamp, t, 2_000_000 * k)
        joint_states.append(js)
        clock = Clock()
        stamp(clock.clock, t, 2_000_000 * k)
        clocks.append(clock)
        status = DiagnosticStatus(level=DiagnosticStatus.WARN if k % 2 else DiagnosticStatus.OK,
                                  name='test_publisher: sensors', message=f'sample {k}',
                                  hardware_id='bench',
                                  values=[KeyValue(key='k', value=str(k)),
                                          KeyValue(key='refused', value=str(3 * k))])
        array_msg = DiagnosticArray(status=[status])
        stamp(array_msg.header.stamp, t, 0)
        diagnostics.append(array_msg)
        marker_array = MarkerArray()
        for i in range(2):
            marker = Marker(ns='arms', id=i, type=Marker.LINE_STRIP, action=Marker.ADD,
                            points=[Point(x=0.01 * k, y=float(i), z=0.0),
                                    Point(x=-0.35, y=0.35 * i, z=0.0)],
                            color=ColorRGBA(r=0.5, g=0.25, b=1.0, a=1.0),
                            lifetime=Duration(sec=0, nanosec=500_000_000),
                            frame_locked=bool(i), text=f'leg {i}')
            marker.header.frame_id = 'world'
            stamp(marker.header.stamp, t, 1000 * i)
            marker.pose.orientation.w = 1.0
            marker.scale.x = 0.01
            marker_array.markers.append(marker)
        markers.append(marker_array)
        estimate = Float64MultiArray(data=[1e-4 * k * j for j in range(56)])
        estimate.layout.dim = [MultiArrayDimension(label='parameters', size=28, stride=56),
                               MultiArrayDimension(label='value_std', size=2, stride=2)]
        estimates.append(estimate)
        pose = PoseStamped(pose=Pose(position=Point(x=0.001 * k, y=-0.002 * k, z=0.0),
                                     orientation=Quaternion(z=np.sin(0.01 * k),
                                                            w=np.cos(0.01 * k))))
        pose.header.frame_id = 'frame'
        stamp(pose.header.stamp, t, 7)
        poses.append(pose)
        path = PathMsg()
        path.header.frame_id = 'frame'
        stamp(path.header.stamp, t, 0)
        for j in range(3):
            waypoint = PoseStamped()
            waypoint.header.frame_id = 'frame'
            waypoint.pose.position.x = 0.05 * j - 0.001 * k
            waypoint.pose.orientation.w = 1.0
            path.poses.append(waypoint)
        paths.append(path)

    trajectory = JointTrajectory(joint_names=['x', 'y', 'psi'])
    stamp(trajectory.header.stamp, 100, 0)
    for j in range(5):
        trajectory.points.append(JointTrajectoryPoint(
            positions=[0.01 * j, -0.01 * j, 0.3 * j], velocities=[0.1, -0.1, 0.0],
            accelerations=[0.0, 0.0, 1.5], time_from_start=Duration(sec=0, nanosec=2_000_000 * j)))

    return {
        'joint_states': (JointState, reliable, joint_states),
        '/clock': (Clock, best_effort, clocks),
        'trajectory': (JointTrajectory, latched, [trajectory]),
        '/diagnostics': (DiagnosticArray, reliable, diagnostics),
        'robot_markers': (MarkerArray, reliable, markers),
        'calibration/estimate': (Float64MultiArray, reliable, estimates),
        'ground_truth/pose': (PoseStamped, reliable, poses),
        'planned_path': (PathMsg, reliable, paths),
    }


def absolute(namespace, topic):
    return topic if topic.startswith('/') else f'{namespace}/{topic}'


def recorder_counts(diagnostics_messages):
    """Per-topic counts from the recorder's latest /diagnostics status."""
    for array_msg in reversed(diagnostics_messages):
        for status in array_msg.status:
            if status.name.endswith('recorder_node: bag'):
                return {kv.key[len('count '):]: int(kv.value)
                        for kv in status.values if kv.key.startswith('count ')}
    return {}


def read_with_rosbags(bag_dir):
    """Read every message with rosbags' AnyReader: {topic: [decoded]}, connections."""
    from rosbags.highlevel import AnyReader

    messages = {}
    with AnyReader([Path(bag_dir)]) as reader:
        connections = {c.topic: c for c in reader.connections}
        for connection, timestamp, raw in reader.messages():
            messages.setdefault(connection.topic, []).append(
                (timestamp, reader.deserialize(raw, connection.msgtype)))
        total = reader.message_count
    return messages, connections, total


def read_with_mcap_ros2(mcap_path):
    """Read every message with mcap_ros2: {topic: [(log_time, decoded)]}, channels."""
    from mcap_ros2.reader import read_ros2_messages

    messages, channels = {}, {}
    for item in read_ros2_messages(str(mcap_path)):
        channels[item.channel.topic] = item.channel
        messages.setdefault(item.channel.topic, []).append((item.log_time_ns, item.ros_msg))
    return messages, channels


def wait_matched(publishers, timeout_sec=15.0):
    deadline = time.monotonic() + timeout_sec
    while time.monotonic() < deadline:
        if all(p.get_subscription_count() > 0 for p in publishers):
            return True
        time.sleep(0.05)
    return False


# ------------------------------------------------------------- pure parts, no ROS graph

@pytest.mark.parametrize('type_name', SUITE_TYPES)
def test_schema_text_parses_to_the_installed_type(type_name):
    """The ros2msg text holds the type and every dependency in rosbag2's layout."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore
    from rosbags.interfaces import Nodetype

    text = message_definitions.full_message_definition(type_name)
    sections = text.split('\n' + '=' * 80 + '\n')
    names = [section.split('\n', 1)[0] for section in sections[1:]]
    assert all(name.startswith('MSG: ') for name in names)
    names = [name[len('MSG: '):] for name in names]
    assert len(names) == len(set(names)), 'a dependency appears twice'
    # Parse the concatenation with rosbags' own parser: it must give the same field
    # layout as rosbags' built-in Jazzy type store, for the type and every dependency.
    store = get_typestore(Stores.ROS2_JAZZY)
    parsed = get_types_from_msg(text, type_name)
    for name, definition in parsed.items():
        assert definition == store.fielddefs[name], name
    # The dependency closure from rosbags' type store: names must be exactly these.
    expected_deps = set()

    def walk(name):
        for _, (kind, detail) in store.fielddefs[name][1]:
            if kind in (Nodetype.ARRAY, Nodetype.SEQUENCE):
                kind, detail = detail[0]
            if kind == Nodetype.NAME and detail not in expected_deps:
                expected_deps.add(detail)
                walk(detail)
    walk(type_name)
    assert {message_definitions.normalise_type_name(n) for n in names} == expected_deps
    assert message_definitions.type_description_hash(type_name) == store.hash_rihs01(type_name)


def test_dependencies_follow_rosbag2_order():
    """Dependencies come sorted and depth first, each once (rosbag2's definition cache)."""
    text = message_definitions.full_message_definition('nav_msgs/msg/Path')
    names = [line[len('MSG: '):] for line in text.splitlines() if line.startswith('MSG: ')]
    assert names == ['geometry_msgs/PoseStamped', 'geometry_msgs/Pose', 'geometry_msgs/Point',
                     'geometry_msgs/Quaternion', 'std_msgs/Header', 'builtin_interfaces/Time']
    assert text.startswith(message_definitions.message_definition_text('nav_msgs/msg/Path'))


def test_bad_type_names_are_refused():
    with pytest.raises(message_definitions.MessageDefinitionError, match="'pkg/msg/Type'"):
        message_definitions.split_type_name('sensor_msgs/srv/SetCameraInfo')
    with pytest.raises(message_definitions.MessageDefinitionError, match='not found'):
        message_definitions.full_message_definition('no_such_pkg/msg/Thing')


def test_qos_profiles_round_trip_through_rosbags():
    """Our YAML string parses in rosbags to the same policies."""
    from rosbags.rosbag2.metadata import parse_qos

    profiles = [bag_writer.OfferedQos(reliability='best_effort', durability='volatile'),
                bag_writer.OfferedQos(history='keep_last', depth=7, reliability=1,
                                      durability=1, deadline_ns=1_500_000_000)]
    text = bag_writer.dump_offered_qos_profiles(profiles)
    parsed = parse_qos(text)
    assert [q.reliability.name for q in parsed] == ['BEST_EFFORT', 'RELIABLE']
    assert [q.durability.name for q in parsed] == ['VOLATILE', 'TRANSIENT_LOCAL']
    assert (parsed[1].deadline.sec, parsed[1].deadline.nsec) == (1, 500_000_000)
    assert parsed[1].depth == 7
    assert bag_writer.parse_offered_qos_profiles(text) == profiles
    with pytest.raises(bag_writer.BagWriterError, match='reliability must be one of'):
        bag_writer.OfferedQos(reliability='sometimes')


def test_writer_refuses_a_non_empty_directory(tmp_path):
    (tmp_path / 'bag').mkdir()
    (tmp_path / 'bag' / 'keep.txt').write_text('precious')
    with pytest.raises(bag_writer.BagWriterError, match='not empty'):
        bag_writer.BagWriter(tmp_path / 'bag')
    with pytest.raises(bag_writer.BagWriterError, match='chunk_size must be >= 1'):
        bag_writer.BagWriter(tmp_path / 'other', chunk_size=0)
    assert (tmp_path / 'bag' / 'keep.txt').read_text() == 'precious'


def test_writer_counts_what_it_cannot_keep(tmp_path):
    writer = bag_writer.BagWriter(tmp_path / 'bag')
    writer.add_topic('/a', 'std_msgs/msg/Float64MultiArray')
    assert not writer.write('/unknown', b'\x00\x01\x00\x00', 1)
    assert not writer.write('/a', b'\x00\x01\x00\x00', -5)
    writer.close()
    assert not writer.write('/a', b'\x00\x01\x00\x00', 10)
    assert writer.lost_count == 3
    assert writer.lost_by_topic == {'/unknown': 1, '/a': 2}
    assert writer.message_count == 0


# ------------------------------------------------------------------ in-process recording

def test_record_every_suite_topic_and_read_it_back(tmp_path):
    """Record all suite message types in-process and compare every message, two readers."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    from crosshead_bringup.recorder_node import record

    namespace = '/crosshead'
    bag_dir = tmp_path / 'suite_bag'
    count = 15
    suite = make_suite_messages(count)
    with ros_helpers.ros_context(DOMAIN_IN_PROCESS) as context:
        node = rclpy.create_node('test_publisher', namespace=namespace, context=context)
        diagnostics_seen = []
        node.create_subscription(DiagnosticArray, '/diagnostics', diagnostics_seen.append, 50)
        publishers = {topic: node.create_publisher(msg_type, topic, qos)
                      for topic, (msg_type, qos, _) in suite.items()}
        # Latched and published before any recorder exists: transient local must bring it.
        publishers['trajectory'].publish(suite['trajectory'][2][0])

        stop, ready, result = threading.Event(), threading.Event(), {}

        def run():
            result['summary'] = record((), bag_dir, context=context, stop_event=stop,
                                       ready_event=ready, discovery_period=0.1)

        thread = threading.Thread(target=run)
        thread.start()
        try:
            with ros_helpers.executor_for(context, node) as executor:
                assert ready.wait(15.0)
                assert wait_matched(list(publishers.values())), 'recorder did not subscribe'
                for k in range(count):
                    for topic, (_, _, messages) in suite.items():
                        if topic != 'trajectory':
                            publishers[topic].publish(messages[k])
                    ros_helpers.spin_until(executor, lambda: False, timeout_sec=0.005)
                expected_counts = {absolute(namespace, t): len(m)
                                   for t, (_, _, m) in suite.items()}
                expected_counts['/diagnostics'] = count  # at least ours; the recorder adds its own

                def all_recorded():
                    counts = recorder_counts(diagnostics_seen)
                    return all(counts.get(t, 0) >= n for t, n in expected_counts.items())
                assert ros_helpers.spin_until(executor, all_recorded, timeout_sec=20.0), \
                    recorder_counts(diagnostics_seen)
        finally:
            stop.set()
            thread.join(20.0)
    summary = result['summary']
    assert summary.lost_count == 0
    assert summary.bag_dir == bag_dir

    info = yaml.safe_load((bag_dir / 'metadata.yaml').read_text())['rosbag2_bagfile_information']
    assert info['version'] == 9
    assert info['storage_identifier'] == 'mcap'
    assert info['relative_file_paths'] == ['suite_bag_0.mcap']
    meta_topics = {t['topic_metadata']['name']: t for t in info['topics_with_message_count']}
    assert info['message_count'] == sum(t['message_count'] for t in meta_topics.values())

    rosbags_messages, connections, total = read_with_rosbags(bag_dir)
    mcap_messages, channels = read_with_mcap_ros2(bag_dir / 'suite_bag_0.mcap')
    assert total == info['message_count'] == sum(len(v) for v in mcap_messages.values())

    for topic, (msg_type, _, sent) in suite.items():
        name = absolute(namespace, topic)
        from_rosbags = [m for _, m in rosbags_messages[name]]
        from_mcap = [m for _, m in mcap_messages[name]]
        if name == '/diagnostics':
            # The recorder's own status shares the topic (as in the suite); keep ours.
            from_rosbags = [m for m in from_rosbags
                            if m.status and m.status[0].name == 'test_publisher: sensors']
            from_mcap = [m for m in from_mcap
                         if m.status and m.status[0].name == 'test_publisher: sensors']
            assert len(rosbags_messages[name]) > len(from_rosbags), 'recorder status missing'
        else:
            assert meta_topics[name]['message_count'] == len(sent)
        expected = [plain(m) for m in sent]
        assert [plain_decoded(m, t) for m, t in zip(from_rosbags, sent)] == expected, name
        assert [plain_decoded(m, t) for m, t in zip(from_mcap, sent)] == expected, name
        assert len(from_rosbags) == len(from_mcap) == len(sent), name

        type_name = meta_topics[name]['topic_metadata']['type']
        assert connections[name].msgtype == type_name
        assert channels[name].message_encoding == 'cdr'
        assert meta_topics[name]['topic_metadata']['type_description_hash'] == \
            message_definitions.type_description_hash(type_name)

    # Offered QoS: in metadata.yaml as maps, in the channel as a YAML string; both parse.
    clock_offer = meta_topics['/clock']['topic_metadata']['offered_qos_profiles']
    assert [q['reliability'] for q in clock_offer] == ['best_effort']
    trajectory = '/crosshead/trajectory'
    channel_offer = bag_writer.parse_offered_qos_profiles(
        channels[trajectory].metadata['offered_qos_profiles'])
    assert [q.durability for q in channel_offer] == ['transient_local']
    rosbags_offer = connections[trajectory].ext.offered_qos_profiles
    assert rosbags_offer[0].durability.name == 'TRANSIENT_LOCAL'
    assert rosbags_offer[0].reliability.name == 'RELIABLE'
    assert connections['/clock'].ext.offered_qos_profiles[0].reliability.name == 'BEST_EFFORT'
    assert DurabilityPolicy.TRANSIENT_LOCAL.value == 1
    assert ReliabilityPolicy.BEST_EFFORT.value == 2

    # Log times are receive times: ordered within a topic, inside the recording.
    js_times = [t for t, _ in mcap_messages['/crosshead/joint_states']]
    assert js_times == sorted(js_times)
    start = info['starting_time']['nanoseconds_since_epoch']
    assert start <= js_times[0] and js_times[-1] <= start + info['duration']['nanoseconds']


def test_recorder_refuses_an_existing_bag(tmp_path):
    from rclpy.parameter import Parameter

    from crosshead_bringup.recorder_node import RecorderConfigError, RecorderNode

    (tmp_path / 'old').mkdir()
    (tmp_path / 'old' / 'metadata.yaml').write_text('rosbag2_bagfile_information: {}\n')
    with ros_helpers.ros_context(DOMAIN_REFUSE) as context:
        with pytest.raises(RecorderConfigError, match='not empty'):
            RecorderNode(context=context,
                         parameter_overrides=[Parameter('output', value=str(tmp_path / 'old'))])
    assert (tmp_path / 'old' / 'metadata.yaml').read_text() == \
        'rosbag2_bagfile_information: {}\n'


def test_recorder_warns_about_a_late_incompatible_publisher(tmp_path):
    """A best-effort publisher joining a topic recorded reliably shows in diagnostics."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64MultiArray

    from crosshead_bringup.recorder_node import record

    with ros_helpers.ros_context(DOMAIN_LATE_PUBLISHER) as context:
        node = rclpy.create_node('first', context=context)
        seen = []
        node.create_subscription(DiagnosticArray, '/diagnostics', seen.append, 20)
        reliable = node.create_publisher(Float64MultiArray, '/estimate', 10)
        stop, ready = threading.Event(), threading.Event()
        thread = threading.Thread(target=record, args=(['/estimate'], tmp_path / 'bag'),
                                  kwargs=dict(context=context, stop_event=stop,
                                              ready_event=ready, discovery_period=0.1))
        thread.start()
        try:
            with ros_helpers.executor_for(context, node) as executor:
                assert ready.wait(15.0) and wait_matched([reliable])
                late = node.create_publisher(
                    Float64MultiArray, '/estimate',
                    QoSProfile(depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))

                def warned():
                    return any(st.level == DiagnosticStatus.WARN and
                               any(kv.key == 'incompatible publisher /estimate'
                                   for kv in st.values)
                               for array_msg in seen for st in array_msg.status)
                assert ros_helpers.spin_until(executor, warned, timeout_sec=15.0)
                assert late.get_subscription_count() == 0
        finally:
            stop.set()
            thread.join(20.0)


# ------------------------------------------------------------------ recorder as a process

def test_recorder_process_refuses_an_existing_bag_with_exit_code_2(tmp_path):
    (tmp_path / 'old').mkdir()
    (tmp_path / 'old' / 'old_0.mcap').write_bytes(b'precious')
    process = start_recorder_process(tmp_path / 'old', DOMAIN_REFUSE)
    output, _ = process.communicate(timeout=60.0)
    assert process.returncode == 2, output
    assert 'not empty' in output
    assert (tmp_path / 'old' / 'old_0.mcap').read_bytes() == b'precious'


def start_recorder_process(bag_dir, domain_id, *extra):
    env = ros_helpers.ros_env(domain_id)
    env['PYTHONPATH'] = os.pathsep.join(
        [str(PACKAGE_DIR)] + ([env['PYTHONPATH']] if env.get('PYTHONPATH') else []))
    command = [sys.executable, '-m', 'crosshead_bringup.recorder_node', '--ros-args',
               '-p', f'output:={bag_dir}', '-p', 'discovery_period:=0.1', *extra]
    return subprocess.Popen(command, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True)


def publish_joint_states_to(process, domain_id, count):
    """Publish count JointStates once the recorder subscribed; wait until it has them all."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from sensor_msgs.msg import JointState

    sent = []
    with ros_helpers.ros_context(domain_id) as context:
        node = rclpy.create_node('drive_bridge', context=context)
        diagnostics_seen = []
        node.create_subscription(DiagnosticArray, '/diagnostics', diagnostics_seen.append, 20)
        publisher = node.create_publisher(JointState, 'joint_states', 100)
        with ros_helpers.executor_for(context, node) as executor:
            assert ros_helpers.spin_until(
                executor, lambda: publisher.get_subscription_count() > 0 or
                process.poll() is not None, timeout_sec=30.0)
            assert process.poll() is None, process.communicate()[0]
            for k in range(count):
                msg = JointState(name=['drive_1', 'drive_2', 'drive_3', 'drive_4'],
                                 position=[k * 0.001, 1.0, 2.0, -k * 0.5],
                                 effort=[0.0, 0.5, -0.5, float(k)])
                stamp(msg.header.stamp, 5, k * 2_000_000)
                msg.header.frame_id = f'sample {k}'
                publisher.publish(msg)
                sent.append(msg)
                ros_helpers.spin_until(executor, lambda: False, timeout_sec=0.002)
            assert ros_helpers.spin_until(
                executor,
                lambda: recorder_counts(diagnostics_seen).get('/joint_states', 0) >= count,
                timeout_sec=20.0), recorder_counts(diagnostics_seen)
    return sent


@pytest.mark.parametrize('stop_signal, domain_id', [(signal.SIGINT, DOMAIN_SIGINT),
                                                     (signal.SIGTERM, DOMAIN_SIGTERM)])
def test_recorder_process_closes_the_bag_on_a_stop_signal(tmp_path, stop_signal, domain_id):
    bag_dir = tmp_path / 'sigint_bag'
    process = start_recorder_process(bag_dir, domain_id)
    try:
        sent = publish_joint_states_to(process, domain_id, 40)
        process.send_signal(stop_signal)
        output, _ = process.communicate(timeout=20.0)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    assert process.returncode == 0, output
    assert 'closed' in output

    messages, connections, _ = read_with_rosbags(bag_dir)
    received = [m for _, m in messages['/joint_states']]
    assert [plain_decoded(m, s) for m, s in zip(received, sent)] == [plain(s) for s in sent]
    assert len(received) == len(sent)
    info = bag_writer.read_metadata(bag_dir)
    counts = {t['topic_metadata']['name']: t['message_count']
              for t in info['topics_with_message_count']}
    assert counts['/joint_states'] == len(sent)
    # A clean close leaves the MCAP with its summary: the seeking reader uses the index.
    from mcap.reader import make_reader
    with open(bag_dir / 'sigint_bag_0.mcap', 'rb') as handle:
        summary = make_reader(handle).get_summary()
    assert summary is not None and summary.statistics.message_count == info['message_count']
    assert summary.chunk_indexes and all(c.compression == 'zstd' for c in summary.chunk_indexes)


def test_recorder_process_killed_hard_leaves_a_readable_bag(tmp_path):
    from mcap.records import Message, Schema
    from mcap_ros2.decoder import DecoderFactory

    bag_dir = tmp_path / 'killed_bag'
    # Small chunks so that several are complete when the recorder dies; no timed flush.
    # Only /joint_states (the topics parameter), so the chunk boundaries are deterministic.
    process = start_recorder_process(bag_dir, DOMAIN_SIGKILL, '-p', 'chunk_size:=3000',
                                     '-p', 'flush_period:=0.0', '-p', "topics:=['joint_states']")
    try:
        sent = publish_joint_states_to(process, DOMAIN_SIGKILL, 80)
        process.send_signal(signal.SIGKILL)
        process.communicate(timeout=20.0)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    assert process.returncode == -signal.SIGKILL
    assert not (bag_dir / 'killed_bag_0.mcap').read_bytes().endswith(b'\x89MCAP0\r\n'), \
        'a killed recorder cannot have written the footer'

    info = bag_writer.read_metadata(bag_dir)  # the provisional file is there
    assert info['version'] == 9
    counts = {t['topic_metadata']['name']: t['message_count']
              for t in info['topics_with_message_count']}
    # Decode what the complete chunks hold, with mcap_ros2's decoder.
    factory = DecoderFactory()
    schemas, channels, received = {}, {}, []
    for record in bag_writer.iter_complete_records(bag_dir / 'killed_bag_0.mcap'):
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif type(record).__name__ == 'Channel':
            channels[record.id] = record
        elif isinstance(record, Message):
            channel = channels[record.channel_id]
            if channel.topic == '/joint_states':
                decode = factory.decoder_for('cdr', schemas[channel.schema_id])
                received.append(decode(record.data))
    assert 0 < len(received) < len(sent), 'expected the tail in the unfinished chunk lost'
    assert counts['/joint_states'] == len(received)
    assert [plain_decoded(m, s) for m, s in zip(received, sent)] == \
        [plain(s) for s in sent[:len(received)]]

    # Recovery gives a complete bag that rosbags opens, with the same messages.
    recovered = bag_writer.recover_bag(bag_dir)
    messages, connections, total = read_with_rosbags(bag_dir)
    assert total == recovered
    from_rosbags = [m for _, m in messages['/joint_states']]
    assert [plain_decoded(m, s) for m, s in zip(from_rosbags, sent)] == \
        [plain(s) for s in sent[:len(received)]]
    assert len(from_rosbags) == len(received)
    assert connections['/joint_states'].ext.offered_qos_profiles[0].reliability.name == \
        'RELIABLE'


def test_recorder_parameters_are_fixed_once_recording(tmp_path):
    """Changing where or how the bag is written mid-recording is refused with a reason."""
    from rclpy.parameter import Parameter

    from crosshead_bringup.recorder_node import RecorderNode

    with ros_helpers.ros_context(DOMAIN_REFUSE) as context:
        node = RecorderNode(context=context,
                            parameter_overrides=[Parameter('output', value=str(tmp_path / 'b'))])
        try:
            results = node.set_parameters([Parameter('chunk_size', value=5),
                                           Parameter('output', value=str(tmp_path / 'c'))])
            assert [r.successful for r in results] == [False, False]
            assert all('read-only' in r.reason for r in results), results
            assert node.get_parameter('chunk_size').value == 1 << 20
        finally:
            node.close()
            node.destroy_node()
    assert bag_writer.read_metadata(tmp_path / 'b')['message_count'] == 0
    assert not (tmp_path / 'c').exists()
