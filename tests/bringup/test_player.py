"""The bag player: a recorded stream comes back with its content, spacing/rate and QoS.

The bag is recorded by the recorder from real publishers (known header stamps, 40 ms
apart); playback goes to real subscribers. Timing tolerances are loose on purpose: this
checks that the rate scales the recorded spacing, not how fast the machine is.

Every ROS test draws its domain id from ros_helpers.next_domain_id (the ros_domain_id
fixture), so no two tests meet on one domain.
"""

import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
PACKAGE_DIR = REPO / 'ros_ws' / 'src' / 'crosshead_bringup'
if str(PACKAGE_DIR) not in sys.path:
    sys.path.insert(0, str(PACKAGE_DIR))

import ros_helpers  # noqa: E402
from crosshead_bringup import bag_writer, player  # noqa: E402

JS = '/crosshead/joint_states'
POSE = '/crosshead/estimated_pose'
TRAJECTORY = '/crosshead/trajectory'
SPACING_S = 0.04
COUNT = 20


def plain(value):
    """An rclpy message as nested dicts and lists (see test_recorder)."""
    import array
    if hasattr(value, 'get_fields_and_field_types'):
        return {name: (getattr(value, name)[0] if kind == 'octet' else plain(getattr(value, name)))
                for name, kind in value.get_fields_and_field_types().items()}
    if isinstance(value, (list, tuple, array.array, np.ndarray)):
        return [plain(item) for item in value]
    return value


def make_stream():
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import JointState
    from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint

    joint_states, poses = [], []
    for k in range(COUNT):
        js = JointState(name=['drive_1', 'drive_2', 'drive_3', 'drive_4'],
                        position=[0.01 * k, -0.02 * k, 1.0 + k, 2.0],
                        velocity=[0.5, 0.5, -0.5, float(k)], effort=[1.0, 2.0, 3.0, -float(k)])
        js.header.stamp.sec = 7
        js.header.stamp.nanosec = k * 40_000_000
        joint_states.append(js)
        pose = PoseStamped()
        pose.header.stamp = js.header.stamp
        pose.header.frame_id = 'frame'
        pose.pose.position.x = 0.001 * k
        pose.pose.orientation.w = 1.0
        poses.append(pose)
    trajectory = JointTrajectory(joint_names=['x', 'y', 'psi'], points=[
        JointTrajectoryPoint(positions=[0.0, 0.1, 0.2], velocities=[1.0, 0.0, 0.0])])
    trajectory.header.stamp.sec = 7
    return joint_states, poses, trajectory


@pytest.fixture(scope='module')
def recorded_bag(tmp_path_factory):
    """Record the stream with the recorder: (bag_dir, joint_states, poses, trajectory)."""
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from rclpy.qos import DurabilityPolicy, QoSProfile
    from sensor_msgs.msg import JointState
    from trajectory_msgs.msg import JointTrajectory

    from crosshead_bringup.recorder_node import record

    bag_dir = tmp_path_factory.mktemp('play') / 'stream'
    joint_states, poses, trajectory = make_stream()
    with ros_helpers.ros_context(ros_helpers.next_domain_id()) as context:
        node = rclpy.create_node('sim', namespace='/crosshead', context=context)
        js_pub = node.create_publisher(JointState, 'joint_states', 50)
        pose_pub = node.create_publisher(PoseStamped, 'estimated_pose', 50)
        trajectory_pub = node.create_publisher(
            JointTrajectory, 'trajectory',
            QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        trajectory_pub.publish(trajectory)
        stop, ready, result = threading.Event(), threading.Event(), {}
        thread = threading.Thread(target=lambda: result.setdefault('summary', record(
            [JS, POSE, TRAJECTORY], bag_dir, context=context, stop_event=stop,
            ready_event=ready, discovery_period=0.1)))
        thread.start()
        try:
            assert ready.wait(15.0)
            deadline = time.monotonic() + 15.0
            while any(p.get_subscription_count() == 0 for p in (js_pub, pose_pub)):
                assert time.monotonic() < deadline, 'recorder did not subscribe'
                time.sleep(0.02)
            time.sleep(0.3)
            next_due = time.monotonic()
            for js, pose in zip(joint_states, poses):
                js_pub.publish(js)
                pose_pub.publish(pose)
                next_due += SPACING_S
                time.sleep(max(0.0, next_due - time.monotonic()))
            time.sleep(0.5)
        finally:
            stop.set()
            thread.join(20.0)
            node.destroy_node()
    counts = result['summary'].topic_counts
    assert counts == {JS: COUNT, POSE: COUNT, TRAJECTORY: 1}, counts
    return bag_dir, joint_states, poses, trajectory


def subscribe(node, msg_type, topic, qos=50):
    received = []
    node.create_subscription(msg_type, topic,
                             lambda msg: received.append((time.monotonic(), msg)), qos)
    return received


def play_in_thread(play):
    result = {}
    thread = threading.Thread(target=lambda: result.setdefault('result', play()))
    thread.start()
    return thread, result


def test_play_at_double_rate_keeps_content_and_halves_spacing(recorded_bag, ros_domain_id):
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from sensor_msgs.msg import JointState

    bag_dir, joint_states, poses, _ = recorded_bag
    log_times = [m.log_time_ns for m in player.iter_bag_messages(bag_dir, [JS])]
    assert len(log_times) == COUNT
    recorded_span = (log_times[-1] - log_times[0]) * 1e-9
    assert recorded_span > 0.6  # the 40 ms spacing made it into the log times

    with ros_helpers.ros_context(ros_domain_id) as context:
        listener = rclpy.create_node('listener', context=context)
        got_js = subscribe(listener, JointState, JS)
        got_pose = subscribe(listener, PoseStamped, POSE)
        play_node = rclpy.create_node('crosshead_player', context=context)
        bag_player = player.BagPlayer(play_node, bag_dir)
        assert sorted(bag_player.publishers) == sorted([JS, POSE, TRAJECTORY])
        with ros_helpers.executor_for(context, listener, play_node) as executor:
            assert ros_helpers.spin_until(
                executor, lambda: all(p.get_subscription_count() > 0 for name, p in
                                      bag_player.publishers.items() if name != TRAJECTORY),
                timeout_sec=15.0)
            thread, result = play_in_thread(lambda: bag_player.play(rate=2.0))
            ros_helpers.spin_until(executor, lambda: not thread.is_alive(), timeout_sec=30.0)
            thread.join()
            assert ros_helpers.spin_until(
                executor, lambda: len(got_js) == COUNT and len(got_pose) == COUNT,
                timeout_sec=10.0), (len(got_js), len(got_pose))

    assert result['result'].published == {JS: COUNT, POSE: COUNT, TRAJECTORY: 1}
    assert [plain(m) for _, m in got_js] == [plain(m) for m in joint_states]
    assert [plain(m) for _, m in got_pose] == [plain(m) for m in poses]
    arrivals = np.array([t for t, _ in got_js])
    played_span = arrivals[-1] - arrivals[0]
    # Half the recorded spacing: far from 1x (0.75 and above) and from a burst (0.4 and below).
    assert 0.4 * recorded_span < played_span < 0.75 * recorded_span, \
        (played_span, recorded_span)
    gaps = np.diff(arrivals)
    recorded_gaps = np.diff(log_times) * 1e-9
    assert 0.3 < np.median(gaps) / np.median(recorded_gaps) < 0.75


def test_topic_filter_and_recorded_qos(recorded_bag, ros_domain_id):
    import rclpy
    from geometry_msgs.msg import PoseStamped
    from rclpy.qos import DurabilityPolicy, QoSProfile
    from sensor_msgs.msg import JointState
    from trajectory_msgs.msg import JointTrajectory

    bag_dir, joint_states, _, trajectory = recorded_bag
    with ros_helpers.ros_context(ros_domain_id) as context:
        listener = rclpy.create_node('listener', context=context)
        got_js = subscribe(listener, JointState, JS)
        got_pose = subscribe(listener, PoseStamped, POSE)
        play_node = rclpy.create_node('crosshead_player', context=context)
        with ros_helpers.executor_for(context, listener, play_node) as executor:
            thread, result = play_in_thread(lambda: player.play_bag(
                bag_dir, node=play_node, rate=8.0, topics=[JS, TRAJECTORY],
                wait_for_subscribers_s=0.0))
            ros_helpers.spin_until(executor, lambda: not thread.is_alive(), timeout_sec=30.0)
            thread.join()
            assert result['result'].published == {JS: COUNT, TRAJECTORY: 1}
            # Only the filtered topics have publishers; pose has none at all.
            assert play_node.count_publishers(POSE) == 0
            assert play_node.count_publishers(JS) == 1
            # The trajectory was republished latched (recorded offer: transient local): a
            # subscriber that joins after playback still gets it.
            late = subscribe(listener, JointTrajectory, TRAJECTORY,
                             QoSProfile(depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL))
            assert ros_helpers.spin_until(executor, lambda: len(late) == 1, timeout_sec=10.0)
            ros_helpers.spin_until(executor, lambda: False, timeout_sec=0.2)
    assert plain(late[0][1]) == plain(trajectory)
    assert got_pose == []
    # Discovery can race the first messages (no wait asked for); what came is in order.
    assert [plain(m) for _, m in got_js] == [plain(m) for m in joint_states[-len(got_js):]]


def test_play_command_in_its_own_process(recorded_bag, ros_domain_id):
    import rclpy
    from sensor_msgs.msg import JointState

    bag_dir, joint_states, _, _ = recorded_bag
    env = ros_helpers.ros_env(ros_domain_id)
    env['PYTHONPATH'] = str(PACKAGE_DIR)
    with ros_helpers.ros_context(ros_domain_id) as context:
        listener = rclpy.create_node('listener', context=context)
        got_js = subscribe(listener, JointState, JS)
        with ros_helpers.executor_for(context, listener) as executor:
            process = subprocess.Popen(
                [sys.executable, '-m', 'crosshead_bringup.player', str(bag_dir),
                 '--rate', '4', '--topics', JS, '--wait-for-subscribers', '20', '--delay', '0.2'],
                env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
            try:
                ros_helpers.spin_until(executor, lambda: process.poll() is not None,
                                       timeout_sec=60.0)
                ros_helpers.spin_until(executor, lambda: len(got_js) == COUNT, timeout_sec=5.0)
            finally:
                if process.poll() is None:
                    process.kill()
                output = process.communicate()[0]
    assert process.returncode == 0, output
    assert f'published {COUNT} message(s)' in output
    assert [plain(m) for _, m in got_js] == [plain(m) for m in joint_states]


def test_play_command_refuses_bad_input(recorded_bag, tmp_path, capsys, monkeypatch,
                                        ros_domain_id):
    monkeypatch.setenv('ROS_DOMAIN_ID', str(ros_domain_id))  # the player's own context
    bag_dir = recorded_bag[0]
    assert player.main([str(tmp_path / 'nothing_here')]) == 2
    assert 'does not exist' in capsys.readouterr().err
    assert player.main([str(bag_dir), '--topics', '/crosshead/nope']) == 2
    err = capsys.readouterr().err
    assert "'/crosshead/nope'" in err and JS in err
    assert player.main([str(bag_dir), '--rate', '0']) == 2
    assert '--rate must be a positive number' in capsys.readouterr().err
    with pytest.raises(player.BagPlayError, match='rate must be a positive number'):
        player.BagPlayer.play(object.__new__(player.BagPlayer), rate=-1.0)


def test_bag_of_a_killed_recorder_plays_its_complete_chunks(recorded_bag, tmp_path):
    """No summary, no footer: the reader falls back to the complete chunks."""
    bag, original = unfinished_copy(recorded_bag, tmp_path)
    cut = list(player.iter_bag_messages(bag))
    assert 0 < len(cut) < len(original)
    assert [(m.data, m.log_time_ns) for m in cut] == \
        [(m.data, m.log_time_ns) for m in original[:len(cut)]]
    topics = player.read_bag_topics(bag)
    assert topics[JS].message_count == len(cut)
    assert bag_writer.read_metadata(bag)['message_count'] == len(cut)


def unfinished_copy(recorded_bag, tmp_path):
    """A copy of the recorded stream as a recorder killed mid-recording leaves it, and the
    messages of its complete chunks."""
    bag_dir = recorded_bag[0]
    writer = bag_writer.BagWriter(tmp_path / 'cut', chunk_size=1500)
    original = list(player.iter_bag_messages(bag_dir, [JS]))
    writer.add_topic(JS, 'sensor_msgs/msg/JointState')
    for message in original:
        writer.write(JS, message.data, message.log_time_ns)
    shutil.copytree(tmp_path / 'cut', tmp_path / 'copy')
    writer.close()
    (tmp_path / 'copy' / 'cut_0.mcap').rename(tmp_path / 'copy' / 'copy_0.mcap')
    metadata = (tmp_path / 'copy' / 'metadata.yaml').read_text()
    (tmp_path / 'copy' / 'metadata.yaml').write_text(metadata.replace('cut_0', 'copy_0'))
    return tmp_path / 'copy', original


def test_play_command_on_an_unfinished_bag_says_so_and_plays_its_complete_chunks(
        recorded_bag, tmp_path, capsys, monkeypatch, ros_domain_id):
    import rclpy
    from sensor_msgs.msg import JointState

    bag, original = unfinished_copy(recorded_bag, tmp_path)
    kept = len(list(player.iter_bag_messages(bag)))
    assert 0 < kept < len(original)
    before = {p.name: p.read_bytes() for p in bag.iterdir()}
    monkeypatch.setenv('ROS_DOMAIN_ID', str(ros_domain_id))
    with ros_helpers.ros_context(ros_domain_id) as context:
        listener = rclpy.create_node('listener', context=context)
        got_js = subscribe(listener, JointState, JS)
        with ros_helpers.executor_for(context, listener) as executor:
            thread, result = play_in_thread(lambda: player.main(
                [str(bag), '--rate', '8', '--delay', '0', '--wait-for-subscribers', '20']))
            ros_helpers.spin_until(executor, lambda: not thread.is_alive(), timeout_sec=60.0)
            thread.join()
            ros_helpers.spin_until(executor, lambda: len(got_js) == kept, timeout_sec=5.0)
    assert result['result'] == 0
    captured = capsys.readouterr()
    notes = [line for line in captured.err.splitlines() if 'unfinished' in line]
    assert len(notes) == 1 and f'playing the {kept} message(s) of its complete chunks' in notes[0]
    assert f'published {kept} message(s)' in captured.out
    assert len(got_js) == kept
    assert {p.name: p.read_bytes() for p in bag.iterdir()} == before, 'play modified the bag'


def test_play_command_refuses_garbage_with_a_reason(tmp_path, capsys, monkeypatch,
                                                    ros_domain_id):
    monkeypatch.setenv('ROS_DOMAIN_ID', str(ros_domain_id))
    (tmp_path / 'bag').mkdir()
    (tmp_path / 'bag' / 'bag_0.mcap').write_bytes(b'no MCAP in here' * 20)
    assert player.main([str(tmp_path / 'bag')]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and 'is not an MCAP file' in err
