"""The recorder and its bag: real publishers, a real recording, two independent readers.

What is checked against what:
- the ros2msg schemas against rosbags' own parser and type store (field layout) and the
  type hashes against rosbags' RIHS01 computation;
- the bag against ``rosbags.highlevel.AnyReader`` (metadata.yaml + MCAP) and
  ``mcap_ros2`` (MCAP alone): every message of every topic must decode to what the
  publishers sent, counts must match, the offered QoS must parse;
- the recorder as its own process: SIGINT closes the bag cleanly (exit 0); SIGKILL leaves a
  provisional metadata.yaml and every complete chunk readable;
- its refusals: every parameter with a wrong type or out of range (a reason naming it, and
  nothing written), a message above max_message_size, a topic whose type is not installed;
  the diagnostics count them.

Every ROS test draws its domain id from ros_helpers.next_domain_id (the ros_domain_id
fixture), so no two tests meet on one domain.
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
import rclpy
import yaml

REPO = Path(__file__).resolve().parents[2]
PACKAGE_DIR = REPO / 'ros_ws' / 'src' / 'crosshead_bringup'
if str(PACKAGE_DIR) not in sys.path:
    sys.path.insert(0, str(PACKAGE_DIR))

import ros_helpers  # noqa: E402
from crosshead_bringup import bag_recover, bag_writer, message_definitions, recorder_settings  # noqa: E402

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
    from builtin_interfaces.msg import Duration
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from geometry_msgs.msg import Point, Pose, PoseStamped, Quaternion
    from nav_msgs.msg import Path as PathMsg
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_msgs.msg import ColorRGBA, Float64MultiArray, MultiArrayDimension
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint
    from visualization_msgs.msg import Marker, MarkerArray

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


def recorder_status(diagnostics_messages):
    """The key-value map of the recorder's latest /diagnostics status ({} before the first)."""
    for array_msg in reversed(diagnostics_messages):
        for status in array_msg.status:
            if status.name == 'recorder_node: bag':
                return {kv.key: kv.value for kv in status.values}
    return {}


def recorder_counts(diagnostics_messages):
    """Per-topic counts from the recorder's latest /diagnostics status."""
    return {key[len('count '):]: int(value)
            for key, value in recorder_status(diagnostics_messages).items()
            if key.startswith('count ')}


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
    from rosbags.interfaces import Nodetype
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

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

def test_record_every_suite_topic_and_read_it_back(tmp_path, ros_domain_id):
    """Record all suite message types in-process and compare every message, two readers."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

    from crosshead_bringup.recorder_node import record

    namespace = '/crosshead'
    bag_dir = tmp_path / 'suite_bag'
    count = 15
    suite = make_suite_messages(count)
    with ros_helpers.ros_context(ros_domain_id) as context:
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

    for topic, (_, _, sent) in suite.items():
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


def test_recorder_refuses_an_existing_bag(tmp_path, ros_domain_id):
    from rclpy.parameter import Parameter

    from crosshead_bringup.recorder_node import RecorderConfigError, RecorderNode

    (tmp_path / 'old').mkdir()
    (tmp_path / 'old' / 'metadata.yaml').write_text('rosbag2_bagfile_information: {}\n')
    with ros_helpers.ros_context(ros_domain_id) as context, pytest.raises(RecorderConfigError, match='not empty'):
        RecorderNode(context=context,
                     parameter_overrides=[Parameter('output', value=str(tmp_path / 'old'))])
    assert (tmp_path / 'old' / 'metadata.yaml').read_text() == \
        'rosbag2_bagfile_information: {}\n'


def test_recorder_warns_about_a_late_incompatible_publisher(tmp_path, ros_domain_id):
    """A best-effort publisher joining a topic recorded reliably shows in diagnostics."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from std_msgs.msg import Float64MultiArray

    from crosshead_bringup.recorder_node import record

    with ros_helpers.ros_context(ros_domain_id) as context:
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

def test_recorder_process_refuses_an_existing_bag_with_exit_code_2(tmp_path, ros_domain_id):
    (tmp_path / 'old').mkdir()
    (tmp_path / 'old' / 'old_0.mcap').write_bytes(b'precious')
    process = start_recorder_process(tmp_path / 'old', ros_domain_id)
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


@pytest.mark.parametrize('stop_signal', [signal.SIGINT, signal.SIGTERM])
def test_recorder_process_closes_the_bag_on_a_stop_signal(tmp_path, stop_signal, ros_domain_id):
    domain_id = ros_domain_id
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


def test_drain_writes_what_is_queued_before_the_bag_closes(tmp_path, ros_domain_id):
    """Messages that reached the recorder's queues but were not taken yet when the stop came
    are written by drain(), before close()."""
    from rclpy.parameter import Parameter
    from rclpy.qos import QoSProfile
    from std_msgs.msg import Float64MultiArray

    from crosshead_bringup.recorder_node import RecorderNode

    count = 300
    with ros_helpers.ros_context(ros_domain_id) as context:
        node = RecorderNode(context=context, parameter_overrides=[
            Parameter('output', value=str(tmp_path / 'bag')), Parameter('discovery_period', value=0.1)])
        probe = rclpy.create_node('probe', context=context)
        publisher = probe.create_publisher(Float64MultiArray, '/estimate', QoSProfile(depth=count))
        try:
            with ros_helpers.executor_for(context, probe, node) as executor:
                assert ros_helpers.spin_until(executor, lambda: '/estimate' in node.recorded_topics and
                                              publisher.get_subscription_count() > 0, timeout_sec=15.0)
                for k in range(count):            # the recorder does not spin meanwhile
                    publisher.publish(Float64MultiArray(data=[float(k)]))
                assert node.writer.message_count == 0
                node.drain(executor)
                assert node.writer.topics['/estimate'].message_count == count
                node.close()
                node.drain(executor)              # closed: nothing more to take
        finally:
            node.close()
            node.destroy_node()
    messages, _, _ = read_with_rosbags(tmp_path / 'bag')
    assert [list(m.data) for _, m in messages['/estimate']] == [[float(k)] for k in range(count)]


def test_recorder_process_writes_a_burst_sent_just_before_the_stop_signal(tmp_path, ros_domain_id):
    """SIGINT right after a burst: the recorder drains what is queued, then closes the bag."""
    from sensor_msgs.msg import JointState

    count = 600
    bag_dir = tmp_path / 'burst_bag'
    process = start_recorder_process(bag_dir, ros_domain_id)
    try:
        with ros_helpers.ros_context(ros_domain_id) as context:
            node = rclpy.create_node('drive_bridge', context=context)
            publisher = node.create_publisher(JointState, 'joint_states', count)
            with ros_helpers.executor_for(context, node) as executor:
                assert ros_helpers.spin_until(
                    executor, lambda: publisher.get_subscription_count() > 0 or
                    process.poll() is not None, timeout_sec=30.0)
                assert process.poll() is None, process.communicate()[0]
                for k in range(count):
                    msg = JointState(name=['drive_1'], position=[float(k)])
                    stamp(msg.header.stamp, 1, k)
                    publisher.publish(msg)
                process.send_signal(signal.SIGINT)
                # the publisher stays until the recorder is done: its history is what drains
                output, _ = process.communicate(timeout=30.0)
    finally:
        if process.poll() is None:
            process.kill()
            process.communicate()
    assert process.returncode == 0, output
    messages, _, _ = read_with_rosbags(bag_dir)
    assert [m.header.stamp.nanosec for _, m in messages['/joint_states']] == list(range(count))


def test_recorder_process_killed_hard_leaves_a_readable_bag(tmp_path, ros_domain_id):
    from mcap.records import Message, Schema
    from mcap_ros2.decoder import DecoderFactory

    bag_dir = tmp_path / 'killed_bag'
    # Small chunks so that several are complete when the recorder dies; no timed flush.
    # Only /joint_states (the topics parameter), so the chunk boundaries are deterministic.
    process = start_recorder_process(bag_dir, ros_domain_id, '-p', 'chunk_size:=3000',
                                     '-p', 'flush_period:=0.0', '-p', "topics:=['joint_states']")
    try:
        sent = publish_joint_states_to(process, ros_domain_id, 80)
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
    for record in bag_recover.RecordScan(bag_dir / 'killed_bag_0.mcap'):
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
    recovery = bag_recover.recover_bag(bag_dir)
    assert not recovery.was_complete and recovery.message_count == len(received)
    messages, connections, total = read_with_rosbags(bag_dir)
    assert total == recovery.message_count
    from_rosbags = [m for _, m in messages['/joint_states']]
    assert [plain_decoded(m, s) for m, s in zip(from_rosbags, sent)] == \
        [plain(s) for s in sent[:len(received)]]
    assert len(from_rosbags) == len(received)
    assert connections['/joint_states'].ext.offered_qos_profiles[0].reliability.name == \
        'RELIABLE'


def test_recorder_parameters_are_fixed_once_recording(tmp_path, ros_domain_id):
    """Changing where or how the bag is written mid-recording is refused with a reason."""
    from rclpy.parameter import Parameter

    from crosshead_bringup.recorder_node import RecorderNode

    with ros_helpers.ros_context(ros_domain_id) as context:
        node = RecorderNode(context=context,
                            parameter_overrides=[Parameter('output', value=str(tmp_path / 'b'))])
        try:
            results = node.set_parameters([Parameter('chunk_size', value=5),
                                           Parameter('output', value=str(tmp_path / 'c'))])
            assert [r.successful for r in results] == [False, False]
            assert all('read-only' in r.reason for r in results), results
            assert node.get_parameter('chunk_size').value == 1 << 20
            batch = node.set_parameters_atomically([Parameter('queue_depth', value=10),
                                                    Parameter('use_sim_time', value=True)])
            assert not batch.successful and 'read-only' in batch.reason
            assert node.get_parameter('use_sim_time').value is False  # the batch changed nothing
            assert node.get_parameter('queue_depth').value == 2000
            counters = {kv.key: kv.value for kv in node.diagnostic_status().values}
            assert counters['parameter_changes_refused'] == '3'
            assert counters['messages_refused_too_large'] == '0'
        finally:
            node.close()
            node.destroy_node()
    assert bag_writer.read_metadata(tmp_path / 'b')['message_count'] == 0
    assert not (tmp_path / 'c').exists()


# ------------------------------------------------------------------------- refusals

BAD_PARAMETERS = [
    ('output', 3.0, "expected a string, got 3.0"),
    ('topics', [1, 2], 'expected a list of topic names'),
    ('topics', ['a b'], "invalid topic name 'a b'"),
    ('exclude_topics', True, 'expected a list of topic names'),
    ('include_hidden_topics', 1, 'expected a bool, got 1'),
    ('discovery_period', 1, 'expected a double in 0.01 .. 60.0, got 1'),
    ('discovery_period', 0.0, 'expected a double in 0.01 .. 60.0, got 0.0'),
    ('discovery_period', float('nan'), 'got nan'),
    ('chunk_size', 'big', "expected an integer in 1 .. 1073741824, got 'big'"),
    ('chunk_size', 0, 'expected an integer in 1 .. 1073741824, got 0'),
    ('chunk_size', 1 << 31, 'got 2147483648'),
    ('compression', 'gzip', "expected one of zstd, lz4, none, got 'gzip'"),
    ('compression', 5, "expected a string, got 5"),
    ('flush_period', -1.0, 'expected a double in 0.0 .. 3600.0, got -1.0'),
    ('flush_period', float('inf'), 'got inf'),
    ('queue_depth', 2.5, 'expected an integer in 1 .. 100000, got 2.5'),
    ('queue_depth', 100001, 'got 100001'),
    ('diagnostics_period', 0.05, 'expected a double in 0.1 .. 60.0, got 0.05'),
    ('lockstep_lag', -0.5, 'expected a double in 0.0 .. 3600.0, got -0.5'),
    ('lockstep_lag', float('nan'), 'got nan'),
    ('horizon_topic', 7, 'expected a string, got 7'),
    ('max_message_size', 0, 'expected an integer in 1 .. 1073741824, got 0'),
    ('max_message_size', 1.5, 'got 1.5'),
]


def test_bad_parameter_table_covers_every_parameter():
    assert {name for name, _, _ in BAD_PARAMETERS} == set(recorder_settings.SPECS)


@pytest.mark.parametrize('name, value, reason', BAD_PARAMETERS)
def test_a_bad_parameter_is_refused_with_its_name_and_nothing_is_written(
        tmp_path, ros_context, name, value, reason):
    from rclpy.parameter import Parameter

    from crosshead_bringup.recorder_node import RecorderConfigError, RecorderNode

    overrides = [Parameter(name, value=value)]
    if name != 'output':
        overrides.append(Parameter('output', value=str(tmp_path / 'bag')))
    with pytest.raises(RecorderConfigError, match=f"parameter '{name}'") as raised:
        RecorderNode(context=ros_context, parameter_overrides=overrides)
    assert reason in str(raised.value)
    assert not (tmp_path / 'bag').exists()


def test_a_batch_with_one_bad_parameter_is_refused_as_a_whole(tmp_path, ros_context):
    from rclpy.parameter import Parameter

    from crosshead_bringup.recorder_node import RecorderConfigError, RecorderNode

    overrides = [Parameter('output', value=str(tmp_path / 'bag')),
                 Parameter('chunk_size', value=4096), Parameter('compression', value='lz4'),
                 Parameter('queue_depth', value=-3)]
    with pytest.raises(RecorderConfigError, match="'queue_depth'.*got -3"):
        RecorderNode(context=ros_context, parameter_overrides=overrides)
    assert not (tmp_path / 'bag').exists()


def test_settings_validate_without_ros():
    values = recorder_settings.validate({'chunk_size': 4096, 'topics': ['/a']})
    assert values['chunk_size'] == 4096 and values['compression'] == 'zstd'
    with pytest.raises(recorder_settings.RecorderSettingsError, match="'colour': unknown"):
        recorder_settings.validate({'colour': 'red'})
    with pytest.raises(recorder_settings.RecorderSettingsError,
                       match="'flush_period': expected a double in 0.0 .. 3600.0, got True"):
        recorder_settings.validate({'flush_period': True})


def test_recorder_process_refuses_a_bad_parameter_with_exit_code_2(tmp_path, ros_domain_id):
    process = start_recorder_process(tmp_path / 'bag', ros_domain_id, '-p', 'chunk_size:=big')
    output, _ = process.communicate(timeout=60.0)
    assert process.returncode == 2, output
    assert ("recorder_node: cannot start: parameter 'chunk_size': expected an integer in "
            "1 .. 1073741824, got 'big'") in output
    assert not (tmp_path / 'bag').exists()


def test_writer_memory_follows_the_largest_message_not_the_recording(tmp_path):
    """Twelve 4 MB messages: the writer's peak memory stays within a few messages."""
    import tracemalloc

    size = 4 << 20
    rng = np.random.default_rng(3)
    payloads = [rng.bytes(size) for _ in range(12)]  # incompressible
    writer = bag_writer.BagWriter(tmp_path / 'big')
    writer.add_topic('/blob', 'std_msgs/msg/UInt8MultiArray')
    tracemalloc.start()
    try:
        baseline = tracemalloc.get_traced_memory()[0]
        for k, payload in enumerate(payloads):
            assert writer.write('/blob', payload, 1000 + k)
        writer.close()
        peak = tracemalloc.get_traced_memory()[1] - baseline
    finally:
        tracemalloc.stop()
    assert peak < 6 * size, f'peak {peak / 2**20:.1f} MiB for {len(payloads)} x 4 MiB'
    from mcap.reader import make_reader
    with open(writer.mcap_path, 'rb') as handle:
        got = [bytes(message.data) for _, _, message in make_reader(handle).iter_messages()]
    assert got == payloads


def test_large_messages_and_unknown_types_do_not_stop_the_recorder(
        tmp_path, ros_domain_id, monkeypatch):
    """A 1e5-point trajectory is recorded whole, a message above max_message_size is counted
    and left out, a topic whose type is not installed is listed and not recorded; the
    recording of everything else goes on."""
    import rclpy
    from builtin_interfaces.msg import Duration
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.serialization import deserialize_message, serialize_message
    from std_msgs.msg import Float64MultiArray, String
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    from crosshead_bringup import recorder_node
    from crosshead_bringup.message_definitions import MessageDefinitionError

    real_message_class = recorder_node.message_class

    def message_class(type_name):  # as on a machine without std_msgs/String installed
        if type_name == 'std_msgs/msg/String':
            raise MessageDefinitionError(f'message type {type_name!r} is not installed')
        return real_message_class(type_name)

    monkeypatch.setattr(recorder_node, 'message_class', message_class)
    limit = 12 << 20
    point = JointTrajectoryPoint(positions=[0.01, -0.02, 0.3], velocities=[0.1, 0.0, -0.1],
                                 accelerations=[0.0, 1.0, 0.0])
    trajectory = JointTrajectory(joint_names=['x', 'y', 'psi'])
    for k in range(100_000):
        point.time_from_start = Duration(sec=k // 500, nanosec=(k % 500) * 2_000_000)
        trajectory.points.append(JointTrajectoryPoint(
            positions=point.positions, velocities=point.velocities,
            accelerations=point.accelerations, time_from_start=point.time_from_start))
    trajectory_bytes = serialize_message(trajectory)
    oversized = Float64MultiArray(data=np.arange(2_000_000, dtype=float))  # 16 MB
    assert len(trajectory_bytes) < limit < len(serialize_message(oversized))
    small = [Float64MultiArray(data=[float(k)] * 3) for k in range(5)]

    bag_dir = tmp_path / 'bag'
    with ros_helpers.ros_context(ros_domain_id) as context:
        node = rclpy.create_node('big_publisher', context=context)
        seen = []
        node.create_subscription(DiagnosticArray, '/diagnostics', seen.append, 20)
        pub_trajectory = node.create_publisher(JointTrajectory, '/crosshead/trajectory', 2)
        pub_array = node.create_publisher(Float64MultiArray, '/arrays', 10)
        pub_chat = node.create_publisher(String, '/chat', 10)
        stop, ready, result = threading.Event(), threading.Event(), {}
        thread = threading.Thread(target=lambda: result.setdefault('summary', recorder_node.record(
            ['/crosshead/trajectory', '/arrays', '/chat'], bag_dir, context=context,
            stop_event=stop, ready_event=ready,
            discovery_period=0.1, diagnostics_period=0.2, max_message_size=limit)))
        thread.start()
        try:
            with ros_helpers.executor_for(context, node) as executor:
                assert ready.wait(15.0)
                assert ros_helpers.spin_until(
                    executor, lambda: pub_trajectory.get_subscription_count() > 0 and
                    pub_array.get_subscription_count() > 0 and
                    'not recorded /chat' in recorder_status(seen), timeout_sec=20.0), \
                    recorder_status(seen)
                pub_chat.publish(String(data='not recorded'))
                pub_trajectory.publish(trajectory)
                pub_array.publish(small[0])
                pub_array.publish(oversized)
                for msg in small[1:]:
                    pub_array.publish(msg)

                def done():
                    status = recorder_status(seen)
                    return (int(status.get('count /arrays', 0)) == len(small) and
                            int(status.get('count /crosshead/trajectory', 0)) == 1 and
                            status.get('messages_refused_too_large') == '1')
                assert ros_helpers.spin_until(executor, done, timeout_sec=30.0), \
                    recorder_status(seen)
                status = recorder_status(seen)
                assert status['too large /arrays'] == '1'
                assert int(status['largest_refused_bytes']) > limit
                assert status['topics_not_recorded'] == '1'
                assert 'not installed' in status['not recorded /chat']
        finally:
            stop.set()
            thread.join(30.0)
    assert result['summary'].topic_counts == {'/crosshead/trajectory': 1, '/arrays': len(small)}
    from mcap.reader import make_reader
    with open(bag_dir / 'bag_0.mcap', 'rb') as handle:
        stored = {channel.topic: [] for channel in make_reader(handle).get_summary()
                  .channels.values()}
        for _, channel, message in make_reader(handle).iter_messages():
            stored[channel.topic].append(bytes(message.data))
    # Compared decoded: rclpy's serialize_message pads its buffer, the wire bytes do not.
    [recorded] = [deserialize_message(data, JointTrajectory)
                  for data in stored['/crosshead/trajectory']]
    assert len(recorded.points) == len(trajectory.points)
    assert [list(p.positions) for p in recorded.points[::9973]] == \
        [list(p.positions) for p in trajectory.points[::9973]]
    assert recorded.points[-1].time_from_start == trajectory.points[-1].time_from_start
    assert [list(deserialize_message(data, Float64MultiArray).data)
            for data in stored['/arrays']] == [list(m.data) for m in small]
    assert '/chat' not in stored


def test_recorder_horizon_follows_the_recorded_stamps_and_lets_go_at_close(tmp_path, ros_domain_id):
    """With lockstep_lag, lockstep/horizon is never more than the lag past the newest recorded
    joint_states stamp and follows it; closing the bag releases every loop."""
    from builtin_interfaces.msg import Time
    from rclpy.parameter import Parameter
    from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Header

    from crosshead_bringup.recorder_node import HORIZON_NEVER_NS, RecorderNode

    lag = 500_000_000
    with ros_helpers.ros_context(ros_domain_id) as context:
        node = RecorderNode(context=context, parameter_overrides=[
            Parameter('output', value=str(tmp_path / 'b')), Parameter('lockstep_lag', value=0.5),
            Parameter('topics', value=['/joint_states'])])
        probe = rclpy.create_node('probe', context=context)
        horizons = []
        probe.create_subscription(Header, 'lockstep/horizon', lambda m: horizons.append(
            m.stamp.sec * 10**9 + m.stamp.nanosec), QoSProfile(
                depth=100, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        pub = probe.create_publisher(JointState, 'joint_states',
                                     QoSProfile(depth=2000, reliability=ReliabilityPolicy.RELIABLE))
        with ros_helpers.executor_for(context, probe) as executor:
            executor.add_node(node)
            assert ros_helpers.spin_until(executor, lambda: horizons and pub.get_subscription_count(), 10.0)
            assert horizons == [lag]                           # nothing recorded yet: the lag from 0
            stamps = [k * 2_000_000 for k in range(800)]       # 1.6 s of states
            for stamp in stamps:
                msg = JointState(name=['drive_1'], position=[0.0])
                msg.header.stamp = Time(sec=stamp // 10**9, nanosec=stamp % 10**9)
                pub.publish(msg)
                executor.spin_once(timeout_sec=0.0)
            assert ros_helpers.spin_until(executor, lambda: node.writer.message_count == len(stamps), 10.0)
            ros_helpers.spin_until(executor, lambda: False, 0.2)
            assert horizons == sorted(horizons)
            assert all(b - a >= lag // 10 for a, b in zip(horizons, horizons[1:]))
            assert stamps[-1] + lag - lag // 10 < horizons[-1] <= stamps[-1] + lag
            # a stamp at or past the horizon is not the waiting sim's: it moves nothing
            count = len(horizons)
            for stamp in (horizons[-1], 2**31 * 10**9):
                msg = JointState(name=['drive_1'], position=[0.0])
                msg.header.stamp = Time(sec=stamp // 10**9 % 2**31, nanosec=stamp % 10**9)
                pub.publish(msg)
            assert ros_helpers.spin_until(executor, lambda: node.writer.message_count == len(stamps) + 2, 10.0)
            ros_helpers.spin_until(executor, lambda: False, 0.2)
            assert len(horizons) == count
            node.close()
            assert ros_helpers.spin_until(executor, lambda: horizons[-1] == HORIZON_NEVER_NS, 5.0)
            executor.remove_node(node)
        node.destroy_node()
