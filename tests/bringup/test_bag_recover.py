"""``crosshead bag recover``: a recorder killed at any moment loses at most its open chunk.

What is checked against what:
- the recorder runs as its own process while a publisher streams joint_states, ground truth,
  drive commands and /clock at 500 Hz (and the other suite types slower); it is killed with
  SIGKILL after seeded random delays. The messages the bag must keep are counted
  independently of the code under test: the mcap library's own stream reader walks the
  killed file's chunk records and expands every chunk whose CRC checks out, up to the
  unfinished tail. After recovery rosbags' strict rosbag2 Reader and the mcap library's
  indexed reader must both give exactly those messages (bytes, log and publish times,
  sequence numbers), and metadata.yaml must count them;
- recovering a complete bag changes no byte; garbage and non-bags fail with one line, exit 1;
- an interrupted recovery (storage file swapped, metadata.yaml not yet) is finished by the
  next call; a recovered copy leaves the bag alone; a damaged chunk keeps what precedes it.
"""

import hashlib
import os
import random
import shutil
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
from crosshead_bringup import bag_recover, bag_writer, cli  # noqa: E402

MAGIC = b'\x89MCAP0\r\n'
SEED = 20261215
MOMENTS = 3
NS = '/crosshead'


# ------------------------------------------------------------------------ helpers

def digest(path):
    """sha256 of every file under path, by relative name."""
    path = Path(path)
    return {str(p.relative_to(path)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(path.rglob('*')) if p.is_file()}


def complete_chunk_messages(mcap_path):
    """{topic: [(log_time, publish_time, sequence, data)]} of the complete chunks of a file,
    read with the mcap library's stream reader (chunks expanded and CRC-checked by it)."""
    from mcap.records import Channel, Chunk, Message
    from mcap.stream_reader import StreamReader, breakup_chunk

    channels, messages = {}, {}
    with open(mcap_path, 'rb') as handle:
        try:
            for record in StreamReader(handle, emit_chunks=True).records:
                if not isinstance(record, Chunk):
                    continue
                for inner in breakup_chunk(record, validate_crc=True):
                    if isinstance(inner, Channel):
                        channels[inner.id] = inner.topic
                        messages.setdefault(inner.topic, [])
                    elif isinstance(inner, Message):
                        messages[channels[inner.channel_id]].append(
                            (inner.log_time, inner.publish_time, inner.sequence,
                             bytes(inner.data)))
        except Exception:  # noqa: BLE001 - the unfinished tail of a killed recorder's file
            pass
    return messages


def read_with_rosbags(bag_dir):
    """{topic: [(log_time, data)]} through rosbags' rosbag2 Reader, every message decoded
    strictly (exact CDR size) with the Jazzy type store; also the connections."""
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    out = {}
    with Reader(bag_dir) as reader:
        connections = {c.topic: c for c in reader.connections}
        for connection, timestamp, raw in reader.messages():
            store.deserialize_cdr(raw, connection.msgtype)
            out.setdefault(connection.topic, []).append((timestamp, bytes(raw)))
        assert reader.message_count == sum(len(v) for v in out.values())
    return out, connections


def read_with_mcap(mcap_path):
    """{topic: [(log_time, publish_time, sequence, data)]} through the indexed mcap reader."""
    from mcap.reader import make_reader

    out = {}
    with open(mcap_path, 'rb') as handle:
        reader = make_reader(handle, validate_crcs=True)
        summary = reader.get_summary()
        for _, channel, message in reader.iter_messages(log_time_order=False):
            out.setdefault(channel.topic, []).append(
                (message.log_time, message.publish_time, message.sequence, bytes(message.data)))
    return out, summary


def metadata_counts(bag_dir):
    info = bag_writer.read_metadata(bag_dir)
    return info, {t['topic_metadata']['name']: t['message_count']
                  for t in info['topics_with_message_count']}


def start_recorder(bag_dir, domain_id, *extra):
    env = ros_helpers.ros_env(domain_id)
    env['PYTHONPATH'] = os.pathsep.join(
        [str(PACKAGE_DIR)] + ([env['PYTHONPATH']] if env.get('PYTHONPATH') else []))
    return subprocess.Popen(
        [sys.executable, '-m', 'crosshead_bringup.recorder_node', '--ros-args',
         '-p', f'output:={bag_dir}', '-p', 'discovery_period:=0.1', *extra],
        env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


class SuiteStream:
    """The suite's topics published from a thread: per 2 ms step joint_states, ground
    truth, drive commands and /clock; markers, estimates and diagnostics slower; a latched
    trajectory once."""

    def __init__(self, domain_id):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
        from geometry_msgs.msg import PoseStamped
        from rclpy.context import Context
        from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
        from rosgraph_msgs.msg import Clock
        from sensor_msgs.msg import JointState
        from std_msgs.msg import Float64MultiArray
        from trajectory_msgs.msg import JointTrajectory, JointTrajectoryPoint
        from visualization_msgs.msg import Marker, MarkerArray

        self.context = Context()
        rclpy.init(context=self.context, domain_id=domain_id)
        node = self.node = rclpy.create_node('stream', namespace=NS, context=self.context)
        deep = QoSProfile(depth=2000)
        self.pubs = {
            'joint_states': node.create_publisher(JointState, 'joint_states', deep),
            'ground_truth': node.create_publisher(PoseStamped, 'ground_truth/pose', deep),
            'drive_commands': node.create_publisher(JointState, 'drive_commands', deep),
            'clock': node.create_publisher(Clock, '/clock', QoSProfile(
                depth=1, reliability=ReliabilityPolicy.BEST_EFFORT)),
            'markers': node.create_publisher(MarkerArray, 'robot_markers', 10),
            'estimate': node.create_publisher(Float64MultiArray, 'calibration/estimate', 10),
            'diagnostics': node.create_publisher(DiagnosticArray, '/diagnostics', 10),
            'trajectory': node.create_publisher(JointTrajectory, 'trajectory', QoSProfile(
                depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL)),
        }
        trajectory = JointTrajectory(joint_names=['x', 'y', 'psi'])
        for k in range(200):
            point = JointTrajectoryPoint(positions=[0.001 * k, 0.0, 0.0],
                                         velocities=[0.5, 0.0, 0.0], accelerations=[0.0] * 3)
            point.time_from_start.nanosec = 2_000_000 * k
            trajectory.points.append(point)
        self.pubs['trajectory'].publish(trajectory)
        self.js = JointState(name=['drive_1', 'drive_2', 'drive_3', 'drive_4'],
                             position=[0.0] * 4, velocity=[0.0] * 4, effort=[0.0] * 4)
        self.cmd = JointState(name=list(self.js.name), effort=[0.0] * 4)
        self.pose = PoseStamped()
        self.pose.header.frame_id = 'world'
        self.clock = Clock()
        self.markers = MarkerArray(markers=[Marker(ns='crosshead', id=i) for i in range(5)])
        self.estimate = Float64MultiArray(data=[0.0] * 56)
        self.diagnostics = DiagnosticArray(status=[DiagnosticStatus(
            name='stream: loop', values=[KeyValue(key='step', value='0')])])
        self._stop = threading.Event()
        self.steps = 0
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def matched(self):
        return all(pub.get_subscription_count() > 0 for pub in self.pubs.values())

    def _run(self):
        next_due = time.monotonic()
        while not self._stop.is_set():
            k = self.steps
            sec, nanosec = divmod(k * 2_000_000, 1_000_000_000)
            for header in (self.js.header, self.cmd.header, self.pose.header):
                header.stamp.sec, header.stamp.nanosec = sec, nanosec
            self.clock.clock.sec, self.clock.clock.nanosec = sec, nanosec
            self.js.position = [0.001 * k + i for i in range(4)]
            self.js.velocity = [0.5, -0.5, 0.25, float(k % 7)]
            self.cmd.effort = [np.sin(0.01 * k), 0.1, -0.1, float(k % 11)]
            self.pose.pose.position.x = 1e-5 * k
            self.pose.pose.orientation.w = 1.0
            self.pubs['joint_states'].publish(self.js)
            self.pubs['ground_truth'].publish(self.pose)
            self.pubs['drive_commands'].publish(self.cmd)
            self.pubs['clock'].publish(self.clock)
            if k % 15 == 0:
                self.pubs['markers'].publish(self.markers)
            if k % 100 == 0:
                self.estimate.data = [1e-6 * k] * 56
                self.pubs['estimate'].publish(self.estimate)
                self.diagnostics.status[0].values[0].value = str(k)
                self.pubs['diagnostics'].publish(self.diagnostics)
            self.steps += 1
            next_due += 0.002
            delay = next_due - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.1:
                next_due = time.monotonic()  # behind: stream on, do not burst

    def close(self):
        self._stop.set()
        self.thread.join(10.0)
        self.node.destroy_node()
        self.context.try_shutdown()


@pytest.fixture(scope='module')
def killed_bags(tmp_path_factory):
    """Bags of recorders killed with SIGKILL at seeded random moments of a stream:
    [(bag_dir, delay [s], flush_period [s])]."""
    rng = random.Random(SEED)
    root = tmp_path_factory.mktemp('killed')
    bags = []
    for moment in range(MOMENTS):
        delay, flush_period = rng.uniform(0.3, 1.5), rng.choice([0.0, 0.25])
        domain_id = ros_helpers.next_domain_id()
        bag_dir = root / f'killed{moment}'
        stream = SuiteStream(domain_id)
        process = start_recorder(bag_dir, domain_id, '-p', 'chunk_size:=16000',
                                 '-p', f'flush_period:={flush_period}')
        try:
            deadline = time.monotonic() + 30.0
            while not stream.matched():
                assert process.poll() is None, process.communicate()[0]
                assert time.monotonic() < deadline, 'the recorder did not subscribe'
                time.sleep(0.02)
            time.sleep(delay)
            process.send_signal(signal.SIGKILL)
            process.communicate(timeout=20.0)
            assert process.returncode == -signal.SIGKILL
        finally:
            if process.poll() is None:
                process.kill()
                process.communicate()
            stream.close()
        bags.append((bag_dir, delay, flush_period))
    return bags


# ---------------------------------------------------------------------- the kill

@pytest.mark.parametrize('moment', range(MOMENTS))
def test_recovered_bag_holds_every_message_of_every_complete_chunk(
        killed_bags, moment, tmp_path, capsys):
    bag_dir, delay, flush_period = killed_bags[moment]
    mcap_path = bag_dir / f'{bag_dir.name}_0.mcap'
    assert not mcap_path.read_bytes().endswith(MAGIC), 'killed, so without footer'
    # readers that need the summary refuse the killed bag
    from rosbags.rosbag2 import Reader, ReaderError
    with pytest.raises(ReaderError, match='magic'):
        Reader(bag_dir).open()

    expected = complete_chunk_messages(mcap_path)
    expected_counts = {topic: len(items) for topic, items in expected.items()}
    for topic in (f'{NS}/joint_states', f'{NS}/ground_truth/pose', f'{NS}/drive_commands'):
        assert expected_counts.get(topic, 0) > 0, (topic, expected_counts, delay)
    _, provisional = metadata_counts(bag_dir)
    # the provisional metadata.yaml lags the chunks on disk by one at most: never ahead
    assert all(provisional.get(topic, 0) <= count for topic, count in expected_counts.items())

    if moment == 0:  # through the command line
        assert cli.main(['bag', 'recover', str(bag_dir)]) == 0
        out = capsys.readouterr().out
        total = sum(expected_counts.values())
        assert f'kept {total} message(s) on {len(expected_counts)} topic(s)' in out
        for topic, count in expected_counts.items():
            assert any(line.split() == [topic, str(count)] for line in out.splitlines()), topic
    else:
        recovery = bag_recover.recover_bag(bag_dir)
        assert not recovery.was_complete and recovery.output_dir == bag_dir
        assert recovery.topic_counts == expected_counts
        assert recovery.message_count == sum(expected_counts.values())
        assert recovery.rewritten_files == (mcap_path.name,)
    assert sorted(p.name for p in bag_dir.iterdir()) == sorted(['metadata.yaml', mcap_path.name])

    # rosbags (strict) and the mcap library read exactly the complete chunks' messages
    by_rosbags, connections = read_with_rosbags(bag_dir)
    by_mcap, summary = read_with_mcap(mcap_path)
    assert {t: sorted(v) for t, v in by_mcap.items()} == \
        {t: sorted(v) for t, v in expected.items() if v}
    assert {t: sorted(v) for t, v in by_rosbags.items()} == \
        {t: sorted((log, data) for log, _, _, data in v) for t, v in expected.items() if v}
    assert summary.statistics.message_count == sum(expected_counts.values())

    info, counts = metadata_counts(bag_dir)
    assert counts == expected_counts
    assert info['message_count'] == sum(expected_counts.values())
    log_times = [item[0] for items in expected.values() for item in items]
    assert info['starting_time']['nanoseconds_since_epoch'] == min(log_times)
    assert info['duration']['nanoseconds'] == max(log_times) - min(log_times)
    assert info['relative_file_paths'] == [mcap_path.name]
    # the offered QoS the recorder stored came along (rosbags matched it against the channel)
    assert connections['/clock'].ext.offered_qos_profiles[0].reliability.name == 'BEST_EFFORT'
    assert connections[f'{NS}/trajectory'].ext.offered_qos_profiles[0].durability.name == \
        'TRANSIENT_LOCAL'

    # a second call finds it complete and changes nothing
    before = digest(bag_dir)
    assert bag_recover.recover_bag(bag_dir).was_complete
    assert digest(bag_dir) == before


# ---------------------------------------------------------------- without ROS

def write_bag(bag_dir, count=400, *, chunk_size=2000, close=True, copy_to=None, copy_after=None):
    """A bag of Float64MultiArray messages on two topics; optionally a copy of the
    directory taken after ``copy_after`` messages (what a hard kill leaves)."""
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    T = store.types
    writer = bag_writer.BagWriter(bag_dir, chunk_size=chunk_size)
    qos = [bag_writer.OfferedQos(history='keep_last', depth=7, reliability='best_effort')]
    writer.add_topic('/a', 'std_msgs/msg/Float64MultiArray', qos)
    writer.add_topic('/b', 'std_msgs/msg/Float64MultiArray')
    for k in range(count):
        msg = T['std_msgs/msg/Float64MultiArray'](
            layout=T['std_msgs/msg/MultiArrayLayout'](dim=[], data_offset=0),
            data=np.arange(8.0) * k)
        writer.write('/a' if k % 3 else '/b', store.serialize_cdr(msg, msg.__msgtype__),
                     10**9 + 1000 * k)
        if copy_to is not None and k + 1 == copy_after:
            shutil.copytree(bag_dir, copy_to)
    if close:
        writer.close()
    return writer


def unfinished_bag(tmp_path, name='cut', count=400, copy_after=250):
    """A bag directory as a recorder killed after ``copy_after`` messages leaves it."""
    source = tmp_path / f'{name}_source'
    write_bag(source, count, copy_to=tmp_path / f'{name}_copy', copy_after=copy_after)
    bag = tmp_path / name
    (tmp_path / f'{name}_copy').rename(bag)
    (bag / f'{source.name}_0.mcap').rename(bag / f'{name}_0.mcap')
    metadata = (bag / 'metadata.yaml').read_text().replace(f'{source.name}_0', f'{name}_0')
    (bag / 'metadata.yaml').write_text(metadata)
    return bag


def test_recover_leaves_a_complete_bag_byte_identical(tmp_path, capsys):
    write_bag(tmp_path / 'done')
    before = digest(tmp_path / 'done')
    for target in (tmp_path / 'done', tmp_path / 'done' / 'done_0.mcap'):
        assert cli.main(['bag', 'recover', str(target)]) == 0
        out = capsys.readouterr().out
        assert 'is complete (400 message(s) on 2 topic(s)); nothing changed' in out
        assert digest(tmp_path / 'done') == before


def garbage_mcap(path):
    (path / 'x.mcap').write_bytes(b'garbage, not MCAP' * 50)
    return path / 'x.mcap'


def empty_mcap(path):
    (path / 'x.mcap').write_bytes(b'')
    return path


def text_file(path):
    (path / 'notes.txt').write_text('hello')
    return path / 'notes.txt'


def sqlite_bag(path):
    (path / 'x.db3').write_bytes(b'SQLite format 3\x00')
    (path / 'metadata.yaml').write_text(yaml.safe_dump({'rosbag2_bagfile_information': {
        'storage_identifier': 'sqlite3', 'relative_file_paths': ['x.db3']}}))
    return path


@pytest.mark.parametrize('make, message', [
    (garbage_mcap, 'is not an MCAP file'),
    (empty_mcap, 'is not an MCAP file'),
    (text_file, 'neither a bag directory nor an .mcap file'),
    (lambda path: path, 'no readable metadata.yaml and no .mcap file'),
    (lambda path: path / 'missing', 'does not exist'),
    (sqlite_bag, "uses storage 'sqlite3'"),
])
def test_recover_refuses_what_is_not_an_mcap_bag(tmp_path, capsys, make, message):
    target = make(tmp_path)
    before = digest(tmp_path)
    assert cli.main(['bag', 'recover', str(target)]) == 1
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith('crosshead bag recover: ')
    assert message in err
    assert digest(tmp_path) == before


def test_recovered_copy_leaves_the_bag_alone(tmp_path):
    bag = unfinished_bag(tmp_path)
    before = digest(bag)
    expected = complete_chunk_messages(bag / 'cut_0.mcap')
    result = bag_recover.recover_bag(bag, output=tmp_path / 'copy')
    assert digest(bag) == before
    assert result.output_dir == tmp_path / 'copy' and not result.was_complete
    assert bag_recover.inspect_bag(tmp_path / 'copy').complete
    assert not bag_recover.inspect_bag(bag).complete
    by_mcap, _ = read_with_mcap(tmp_path / 'copy' / 'cut_0.mcap')
    assert by_mcap == expected
    with pytest.raises(bag_recover.BagRecoveryError, match='not an empty directory'):
        bag_recover.recover_bag(bag, output=tmp_path / 'copy')


def test_an_interrupted_recovery_is_finished_by_the_next(tmp_path):
    bag = unfinished_bag(tmp_path)
    # a provisional metadata.yaml one chunk behind (the recorder died between a chunk and
    # its rewrite): it counts fewer messages than the file holds
    provisional = yaml.safe_load((bag / 'metadata.yaml').read_text())
    info = provisional['rosbag2_bagfile_information']
    info['topics_with_message_count'][0]['message_count'] -= 3
    info['message_count'] -= 3
    first = bag_recover.recover_bag(bag)
    recovered_mcap = (bag / 'cut_0.mcap').read_bytes()
    # as if the process died after swapping the storage file, before metadata.yaml, and
    # left its staging folder behind
    (bag / 'metadata.yaml').write_text(yaml.safe_dump(provisional, sort_keys=False))
    (bag / bag_recover.STAGING_DIR).mkdir()
    (bag / bag_recover.STAGING_DIR / 'cut_0.mcap').write_bytes(b'half a file')
    inspection = bag_recover.inspect_bag(bag)
    assert not inspection.unfinished_files and 'metadata.yaml' in inspection.metadata_problem
    second = bag_recover.recover_bag(bag)
    assert second.metadata_rewritten and not second.rewritten_files
    assert second.topic_counts == first.topic_counts
    assert (bag / 'cut_0.mcap').read_bytes() == recovered_mcap
    assert bag_recover.inspect_bag(bag).complete
    assert not (bag / bag_recover.STAGING_DIR).exists()
    assert metadata_counts(bag)[1] == first.topic_counts


def test_a_damaged_chunk_keeps_what_comes_before_it(tmp_path):
    write_bag(tmp_path / 'bag', 400)
    path = tmp_path / 'bag' / 'bag_0.mcap'
    data = bytearray(path.read_bytes())
    from mcap.reader import make_reader
    with open(path, 'rb') as handle:
        chunks = make_reader(handle).get_summary().chunk_indexes
    victim = chunks[len(chunks) // 2]
    written, _ = read_with_mcap(path)
    before_damage = sorted(item for items in written.values() for item in items
                           if item[0] < victim.message_start_time)
    middle = victim.chunk_start_offset + victim.chunk_length // 2
    data[middle:middle + 16] = bytes(16)  # bit rot inside the compressed records
    del data[-40:]  # and no footer
    path.write_bytes(bytes(data))
    result = bag_recover.recover_bag(tmp_path / 'bag')
    assert result.chunks == len(chunks) // 2
    assert 'damaged' in result.reasons[0]
    by_mcap, _ = read_with_mcap(path)
    kept = sorted(item for items in by_mcap.values() for item in items)
    # exactly the messages of the chunks before the damaged one
    assert kept == before_damage and result.message_count == len(kept) > 0


@pytest.mark.parametrize('cut', random.Random(SEED).sample(range(200, 9000), 10))
def test_a_file_cut_anywhere_keeps_the_chunks_before_the_cut(tmp_path, cut):
    """Cut a complete file at arbitrary bytes (inside chunks, headers, indexes): what is kept
    is what the original's chunk index places wholly before the cut."""
    from mcap.reader import make_reader

    write_bag(tmp_path / 'bag', 400, chunk_size=700)
    path = tmp_path / 'bag' / 'bag_0.mcap'
    with open(path, 'rb') as handle:
        reader = make_reader(handle)
        indexes = reader.get_summary().chunk_indexes
        written = [(message.log_time, bytes(message.data))
                   for _, _, message in reader.iter_messages()]
    assert cut < indexes[-1].chunk_start_offset
    whole = [index for index in indexes if index.chunk_start_offset + index.chunk_length <= cut]
    last_time = max((index.message_end_time for index in whole), default=-1)
    expected = sorted(item for item in written if item[0] <= last_time)
    path.write_bytes(path.read_bytes()[:cut])
    result = bag_recover.recover_bag(tmp_path / 'bag')
    assert result.chunks == len(whole) and result.message_count == len(expected)
    by_mcap, _ = read_with_mcap(path)
    assert sorted((log, data) for items in by_mcap.values() for log, _, _, data in items) == \
        expected
    # what is left out starts after the last whole chunk (and its message indexes)
    end_of_whole = whole[-1].chunk_start_offset + whole[-1].chunk_length if whole else 0
    assert 0 <= result.dropped_bytes <= cut - end_of_whole


def test_a_bag_still_being_recorded_is_not_rewritten(tmp_path):
    writer = write_bag(tmp_path / 'live', 300, close=False)
    before = digest(tmp_path / 'live')
    inspection = bag_recover.inspect_bag(tmp_path / 'live')
    assert inspection.files_in_use and 'running recorder' in inspection.describe()
    with pytest.raises(bag_recover.BagRecoveryError, match='still being recorded'):
        bag_recover.recover_bag(tmp_path / 'live')
    assert digest(tmp_path / 'live') == before
    # its complete chunks can still be read into a copy (what report does)
    copy = bag_recover.recover_bag(tmp_path / 'live', output=tmp_path / 'copy')
    assert 0 < copy.message_count < 300
    writer.close()
    assert bag_recover.inspect_bag(tmp_path / 'live').complete
