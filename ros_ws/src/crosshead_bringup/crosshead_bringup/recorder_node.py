"""Recorder node: every topic of the suite, raw CDR, into a rosbag2 MCAP bag.

Executable ``recorder_node`` (DESIGN §2). It behaves like ``ros2 bag record`` with the
MCAP storage, within what the suite needs:

- Topics: the ``topics`` parameter, or, when it is empty, every topic discovered at start
  and as topics appear (a timer calls ``get_topic_names_and_types`` every
  ``discovery_period``). Hidden topics (a name segment starting with '_') are skipped as
  rosbag2 does unless ``include_hidden_topics``. A topic is subscribed once it has a
  publisher other than this node, so ``/rosout``, ``/parameter_events`` and
  ``/diagnostics`` are recorded when other nodes publish them (as ``ros2 bag record -a``
  does) but this node's own publications alone never make a topic.
- QoS: the subscription adapts to the publishers as rosbag2 does: reliable if every
  publisher is reliable, else best effort (``/clock``); transient local if every publisher
  is, so a latched ``trajectory`` published before the recorder started is still
  recorded. The publishers' offered profiles go into the channel metadata and
  metadata.yaml, for playback with the same QoS.
- Times: log time = publish time = receive time on this node's clock (wall time, or sim
  time with ``use_sim_time``), as rosbag2 records them.
- Loss: messages the middleware reports lost (message-lost event, where the RMW supports
  it) and messages the writer could not keep are counted; ``/diagnostics`` carries the
  counts at 1 Hz.
- Refusals: the node records serialized bytes, so no message content can hurt it. A
  message above ``max_message_size`` is not recorded but counted (so memory stays within
  a few times the largest message kept); a topic whose type is not installed here, or
  that has several types, is not recorded and is listed with the reason; a parameter is
  refused at start with a reason naming it, what was expected and what came (exit code 2),
  and every attempt to change one while recording is refused (read-only) and counted.
- Shutdown (``crosshead_ros.main.run_node``): SIGINT and SIGTERM stop spinning; the node
  then drains what is still queued (:meth:`RecorderNode.drain`), closes the MCAP (summary,
  footer) and writes the final metadata.yaml; the process exits 0. Killed hard, the bag
  keeps every complete chunk and a provisional metadata.yaml (see
  :mod:`crosshead_bringup.bag_writer`).

The plumbing is crosshead_ros's: parameters declared from :mod:`.recorder_settings`' table,
the status ``recorder_node: bag`` on /diagnostics, the QoS of its own publishers.
"""

from __future__ import annotations

import dataclasses
import datetime
import importlib
import struct
import sys
import threading
import time
from collections.abc import Sequence
from functools import partial
from pathlib import Path

import rclpy
import rclpy.exceptions
from rclpy._rclpy_pybind11 import RCLError
from rclpy.clock import Clock, ClockType
from rclpy.executors import SingleThreadedExecutor
from rclpy.node import Node
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from crosshead_bringup import recorder_settings as settings
from crosshead_bringup.bag_writer import BagWriter, BagWriterError, OfferedQos
from crosshead_bringup.message_definitions import MessageDefinitionError
from crosshead_ros import diagnostics, qos
from crosshead_ros.conversions import set_stamp
from crosshead_ros.errors import StartupError
from crosshead_ros.main import run_node
from crosshead_ros.parameters import NamedRefusals, declare, declare_string_array

NODE_NAME = 'recorder_node'
DIAGNOSTICS_TOPIC = '/diagnostics'


#: A horizon that holds no loop (the sim's HORIZON_NEVER_NS).
HORIZON_NEVER_NS = (2**31 - 1) * 1_000_000_000 + 999_999_999


def header_stamp_ns(data: bytes) -> int | None:
    """The header stamp [ns] of a serialized message whose first field is a std_msgs/Header
    (JointState, PoseStamped, ...): after the 4-byte CDR encapsulation, int32 sec and uint32
    nanosec. None for data too short to hold one."""
    if len(data) < 12:
        return None
    sec, nanosec = struct.unpack_from('<iI' if data[1] & 1 else '>iI', data, 4)
    return sec * 1_000_000_000 + nanosec


class RecorderConfigError(StartupError):
    """A recorder parameter is invalid or makes recording impossible (an existing bag);
    ``field`` names the parameter."""


def message_class(type_name: str):
    """Import the Python class of a ROS message type.

    Args:
        type_name: 'pkg/msg/Type'.

    Raises:
        MessageDefinitionError: the name is not a message type or its package is missing.
    """
    parts = type_name.split('/')
    if len(parts) != 3 or parts[1] != 'msg':
        raise MessageDefinitionError(f"expected a message type 'pkg/msg/Type', got {type_name!r}")
    try:
        return getattr(importlib.import_module(f'{parts[0]}.msg'), parts[2])
    except (ImportError, AttributeError) as error:
        raise MessageDefinitionError(
            f'message type {type_name!r} is not installed: {error}') from None


def offered_qos_from_profile(profile: QoSProfile) -> OfferedQos:
    """Convert an rclpy QoS profile (as discovery reports it) to the bag's form."""
    return OfferedQos(
        history=int(profile.history),
        depth=int(profile.depth),
        reliability=int(profile.reliability),
        durability=int(profile.durability),
        deadline_ns=int(profile.deadline.nanoseconds),
        lifespan_ns=int(profile.lifespan.nanoseconds),
        liveliness=int(profile.liveliness),
        liveliness_lease_duration_ns=int(profile.liveliness_lease_duration.nanoseconds),
        avoid_ros_namespace_conventions=bool(profile.avoid_ros_namespace_conventions),
    )


def adapt_request_to_offers(profiles: Sequence[QoSProfile], depth: int) -> QoSProfile:
    """Choose a subscription QoS that connects to every publisher (rosbag2's rule).

    Args:
        profiles: the offered profiles of the topic's publishers.
        depth: history depth of the subscription.

    Returns:
        Keep-last ``depth``; reliable only if every publisher is reliable; transient local
        only if every publisher is.
    """
    reliable = bool(profiles) and all(
        p.reliability == ReliabilityPolicy.RELIABLE for p in profiles)
    transient_local = bool(profiles) and all(
        p.durability == DurabilityPolicy.TRANSIENT_LOCAL for p in profiles)
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=depth,
        reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if transient_local
                    else DurabilityPolicy.VOLATILE))


def is_hidden_topic(name: str) -> bool:
    """True if a segment of the topic name starts with '_' (ROS hidden topic)."""
    return any(segment.startswith('_') for segment in name.split('/') if segment)


def default_bag_name(now: datetime.datetime | None = None) -> str:
    """rosbag2's default bag directory name, rosbag2_YYYY_MM_DD-HH_MM_SS."""
    now = now or datetime.datetime.now()
    return now.strftime('rosbag2_%Y_%m_%d-%H_%M_%S')


class RecorderNode(NamedRefusals, Node):
    """The recorder: discovers topics, subscribes raw, writes a bag.

    Parameters (all read-only; :mod:`crosshead_bringup.recorder_settings` has the table):
        output (string): bag directory; must not exist or be empty; '' = rosbag2's
            default name in the working directory.
        topics (string[]): topics to record (relative names resolved in the node's
            namespace); empty = every topic discovered.
        exclude_topics (string[]): topics never recorded.
        include_hidden_topics (bool): also record hidden topics when recording all.
        discovery_period (double) [s]: how often the graph is searched for new topics.
        chunk_size (int) [bytes]: uncompressed MCAP chunk size.
        compression (string): 'zstd', 'lz4' or 'none'.
        flush_period (double) [s]: close the open chunk at least this often, bounding what
            a hard kill can lose; 0 = only when a chunk is full.
        queue_depth (int): history depth of each subscription.
        diagnostics_period (double) [s]: period of the /diagnostics status.
        max_message_size (int) [bytes]: larger serialized messages are counted, not recorded.

    Raises:
        RecorderConfigError: a parameter has the wrong type or is out of range (the message
            names it, what was expected and what came), or the output cannot be used.
    """

    def __init__(self, **kwargs):
        super().__init__(NODE_NAME, **kwargs)
        try:
            values = self._declare_parameters()
            self._wanted = self._topic_names(values, 'topics')
            self._excluded = self._topic_names(values, 'exclude_topics')
        except RecorderConfigError:
            self.destroy_node()
            raise
        output = values['output'] or default_bag_name()
        self._include_hidden = values['include_hidden_topics']
        self._queue_depth = values['queue_depth']
        self._max_message_size = values['max_message_size']
        self._lag_ns = int(round(values['lockstep_lag'] * 1e9))
        self._horizon_topic = self.resolve_topic_name(values['horizon_topic'])
        self._horizon_ns: int | None = None
        try:
            self.writer = BagWriter(output, chunk_size=values['chunk_size'],
                                    compression=values['compression'],
                                    library='crosshead_bringup recorder_node')
        except (BagWriterError, OSError) as error:
            self.destroy_node()
            raise RecorderConfigError('output', f'cannot write a bag to {output!r}: {error}') from None

        self._subscriptions_by_topic: dict = {}
        self._skipped_topics: dict[str, str] = {}
        self._requested_qos: dict[str, QoSProfile] = {}
        self._incompatible_topics: set[str] = set()
        self._too_large: dict[str, int] = {}
        self._largest_refused = 0
        self._parameter_changes_refused = 0
        self._lock = threading.Lock()
        self._closed = False
        # Every recorder parameter is read-only, so rclpy refuses any change after start;
        # this callback sees each attempt first and counts it for the diagnostics.
        self.add_pre_set_parameters_callback(self._count_refused_changes)

        from diagnostic_msgs.msg import DiagnosticArray
        self._diagnostics_publisher = self.create_publisher(
            DiagnosticArray, DIAGNOSTICS_TOPIC, qos.reliable())
        self._horizon_publisher = None
        if self._lag_ns > 0:
            from std_msgs.msg import Header
            self._horizon_publisher = self.create_publisher(Header, 'lockstep/horizon',
                                                            qos.latched())
            self._publish_horizon(self._lag_ns)
        # Timers on the steady clock: with use_sim_time the node clock stands still until the
        # first /clock, and discovery must run before that to catch the run's first messages.
        steady = Clock(clock_type=ClockType.STEADY_TIME)
        self._discovery_timer = self.create_timer(values['discovery_period'], self.discover,
                                                  clock=steady)
        self._diagnostics_timer = self.create_timer(
            values['diagnostics_period'], self.publish_diagnostics, clock=steady)
        flush_period = values['flush_period']
        self._flush_timer = (self.create_timer(flush_period, self.writer.flush, clock=steady)
                             if flush_period > 0.0 else None)
        self.get_logger().info(
            f'recording to {self.writer.bag_dir} '
            f'({"topics " + ", ".join(sorted(self._wanted)) if self._wanted else "all topics"})')
        self.discover()

    def _declare_parameters(self) -> dict:
        """Declare the table's parameters; return their checked values.

        Raises:
            RecorderConfigError: the first invalid one, named.
        """
        try:
            values = declare(self, [spec for spec in settings.PARAMETERS
                                    if spec.name not in settings.STRING_ARRAYS])
            for name in settings.STRING_ARRAYS:
                values[name] = declare_string_array(self, name, settings.SPECS[name].description,
                                                    expected=settings.expected(name))
            return settings.validate(values)
        except StartupError as error:    # one error class for users of record() too
            raise RecorderConfigError(error.field, error.message) from None

    def _topic_names(self, values: dict, name: str) -> set[str]:
        resolved = set()
        for topic in values[name]:
            try:
                resolved.add(self.resolve_topic_name(topic))
            except (rclpy.exceptions.NameValidationException, ValueError,
                    RCLError) as error:
                reason = str(error).split(', at ')[0]  # rcl appends its source location
                raise RecorderConfigError(
                    name, f'expected {settings.expected(name)}, got the invalid topic name '
                          f'{topic!r} ({reason})') from None
        return resolved

    def _count_refused_changes(self, parameters: list) -> list:
        descriptors = self._descriptors
        self._parameter_changes_refused += sum(
            1 for parameter in parameters
            if parameter.name in descriptors and descriptors[parameter.name].read_only)
        return parameters

    # -------------------------------------------------------------- discovery

    def _is_wanted(self, name: str) -> bool:
        if name in self._excluded:
            return False
        if self._wanted:
            return name in self._wanted
        return self._include_hidden or not is_hidden_topic(name)

    def discover(self) -> None:
        """Subscribe to every wanted topic that has a publisher other than this node."""
        if self._closed:
            return
        own = (self.get_name(), self.get_namespace())
        for name, types in self.get_topic_names_and_types():
            if name in self._subscriptions_by_topic:
                self._check_new_publishers(name, own)
                continue
            if not self._is_wanted(name):
                continue
            if len(types) != 1:
                self._skip(name, f'has {len(types)} types {types}; rosbag2 records one type')
                continue
            publishers = [info for info in self.get_publishers_info_by_topic(name)
                          if (info.node_name, info.node_namespace) != own]
            if not publishers:
                continue
            self._subscribe(name, types[0], publishers)

    def _check_new_publishers(self, name: str, own) -> None:
        # A publisher that joined after the subscription was made and cannot match it
        # (best effort against our reliable, volatile against our transient local) is not
        # recorded; say so once per topic, as rosbag2 warns about mixed offers.
        if name in self._incompatible_topics:
            return
        requested = self._requested_qos[name]
        for info in self.get_publishers_info_by_topic(name):
            if (info.node_name, info.node_namespace) == own:
                continue
            offered = info.qos_profile
            if (requested.reliability == ReliabilityPolicy.RELIABLE and
                    offered.reliability == ReliabilityPolicy.BEST_EFFORT) or (
                    requested.durability == DurabilityPolicy.TRANSIENT_LOCAL and
                    offered.durability == DurabilityPolicy.VOLATILE):
                self._incompatible_topics.add(name)
                self.get_logger().warning(
                    f'{name}: publisher {info.node_namespace.rstrip("/")}/{info.node_name} '
                    f'offers {offered.reliability.name.lower()}/'
                    f'{offered.durability.name.lower()}, incompatible with the recording '
                    f'subscription ({requested.reliability.name.lower()}/'
                    f'{requested.durability.name.lower()}); its messages are not recorded')
                return

    def _skip(self, name: str, reason: str) -> None:
        if self._skipped_topics.get(name) != reason:
            self._skipped_topics[name] = reason
            self.get_logger().warning(f'not recording {name}: {reason}')

    def _subscribe(self, name: str, type_name: str, publishers) -> None:
        from rclpy.event_handler import SubscriptionEventCallbacks

        try:
            msg_type = message_class(type_name)
            profiles = [info.qos_profile for info in publishers]
            offered = [offered_qos_from_profile(profile) for profile in profiles]
            type_hash = str(publishers[0].topic_type_hash)
            if not type_hash.startswith('RIHS01_'):
                type_hash = None  # let the writer read the installed type description
            self.writer.add_topic(name, type_name, offered, type_hash=type_hash)
        except (MessageDefinitionError, BagWriterError) as error:
            self._skip(name, str(error))
            return
        qos = adapt_request_to_offers(profiles, self._queue_depth)
        callbacks = SubscriptionEventCallbacks(
            message_lost=partial(self._on_message_lost, name))
        try:
            subscription = self.create_subscription(
                msg_type, name, partial(self._on_message, name), qos, raw=True,
                event_callbacks=callbacks)
        except Exception as error:  # noqa: BLE001 - e.g. a type support that fails to load
            self._skip(name, f'cannot subscribe: {type(error).__name__}: {error}')
            return
        self._subscriptions_by_topic[name] = subscription
        self._requested_qos[name] = qos
        self._skipped_topics.pop(name, None)
        self.get_logger().info(
            f'recording {name} [{type_name}] '
            f'{qos.reliability.name.lower()}/{qos.durability.name.lower()} '
            f'from {len(publishers)} publisher(s)')

    # -------------------------------------------------------------- callbacks

    def _on_message(self, topic: str, data: bytes) -> None:
        if len(data) > self._max_message_size:
            self._too_large[topic] = self._too_large.get(topic, 0) + 1
            self._largest_refused = max(self._largest_refused, len(data))
            self.get_logger().warning(
                f'not recording a {len(data)}-byte message on {topic}: above max_message_size '
                f'({self._max_message_size} bytes)', throttle_duration_sec=5.0)
            return
        self.writer.write(topic, data, self.get_clock().now().nanoseconds)
        if self._horizon_publisher is not None and topic == self._horizon_topic:
            stamp = header_stamp_ns(data)
            # A sim waiting for this horizon publishes nothing stamped at or past it, so such
            # a stamp is someone else's and moves nothing. The horizon follows in steps of a
            # tenth of the lag: it need not follow every message.
            if (stamp is not None and stamp < self._horizon_ns
                    and stamp + self._lag_ns >= self._horizon_ns + self._lag_ns // 10):
                self._publish_horizon(stamp + self._lag_ns)

    def _publish_horizon(self, horizon_ns: int) -> None:
        from std_msgs.msg import Header
        self._horizon_ns = horizon_ns = min(horizon_ns, HORIZON_NEVER_NS)
        header = Header(frame_id=self.get_name())
        set_stamp(header.stamp, horizon_ns)
        self._horizon_publisher.publish(header)

    def _on_message_lost(self, topic: str, info) -> None:
        self.writer.count_lost(topic, int(getattr(info, 'total_count_change', 1)))

    def publish_diagnostics(self) -> None:
        """Publish the recorder's status and counters on /diagnostics."""
        self._diagnostics_publisher.publish(
            diagnostics.array(self.get_clock().now().to_msg(), [self.diagnostic_status()]))

    def diagnostic_status(self):
        """The recorder's diagnostic_msgs/DiagnosticStatus "recorder_node: bag": level,
        message and counters."""
        writer = self.writer
        lost = writer.lost_count
        if writer.last_error:
            level, message = 'error', f'write error: {writer.last_error}'
        elif lost:
            level, message = 'warn', f'{lost} message(s) could not be kept'
        elif self._incompatible_topics:
            level, message = 'warn', ('publisher(s) with incompatible QoS on '
                                      f'{", ".join(sorted(self._incompatible_topics))}')
        elif self._too_large or self._skipped_topics:
            level, message = 'warn', (f'{sum(self._too_large.values())} message(s) above '
                                      f'max_message_size, {len(self._skipped_topics)} topic(s) '
                                      'not recorded')
        else:
            level, message = 'ok', f'recording {len(self._subscriptions_by_topic)} topic(s)'
        values = [
            ('bag', str(writer.bag_dir)),
            ('topics_recorded', str(len(self._subscriptions_by_topic))),
            ('messages_written', str(writer.message_count)),
            ('messages_lost', str(lost)),
            ('bytes_written', str(writer.bytes_written)),
            ('chunks_written', str(writer.chunks_written)),
            ('messages_refused_too_large', str(sum(self._too_large.values()))),
            ('largest_refused_bytes', str(self._largest_refused)),
            ('topics_not_recorded', str(len(self._skipped_topics))),
            ('parameter_changes_refused', str(self._parameter_changes_refused)),
        ]
        values += [(f'not recorded {name}', reason)
                   for name, reason in sorted(self._skipped_topics.items())]
        values += [(f'too large {name}', str(count))
                   for name, count in sorted(self._too_large.items())]
        values += [(f'incompatible publisher {name}', 'not recorded')
                   for name in sorted(self._incompatible_topics)]
        values += [(f'count {name}', str(record.message_count))
                   for name, record in sorted(writer.topics.items())]
        values += [(f'lost {name}', str(count))
                   for name, count in sorted(writer.lost_by_topic.items())]
        return diagnostics.status(self.get_name(), 'bag', level, message, dict(values),
                                  hardware_id=str(writer.bag_dir))

    # --------------------------------------------------------------- shutdown

    @property
    def recorded_topics(self) -> list[str]:
        """Names of the topics subscribed so far."""
        return sorted(self._subscriptions_by_topic)

    def drain(self, executor) -> None:
        """After a stop request, keep writing what is already queued (see :func:`drain`)."""
        if not self._closed:
            drain(executor, self)

    def close(self) -> None:
        """Stop recording: drop the subscriptions and timers, finish the bag. Idempotent."""
        with self._lock:
            if self._closed:
                return
            self._closed = True
        for timer in (self._discovery_timer, self._diagnostics_timer, self._flush_timer):
            if timer is not None:
                self.destroy_timer(timer)
        for subscription in self._subscriptions_by_topic.values():
            self.destroy_subscription(subscription)
        if self._horizon_publisher is not None:
            self._publish_horizon(HORIZON_NEVER_NS)     # recording no more: hold no loop
        self.writer.close()
        self.get_logger().info(
            f'bag {self.writer.bag_dir} closed: {self.writer.message_count} message(s) on '
            f'{len(self._subscriptions_by_topic)} topic(s), {self.writer.lost_count} lost')


@dataclasses.dataclass(frozen=True)
class RecordSummary:
    """What a recording produced."""

    bag_dir: Path
    message_count: int
    lost_count: int
    topic_counts: dict[str, int]


def record(topics: Sequence[str] = (), output='', *, context=None,
           stop_event: threading.Event | None = None, duration: float | None = None,
           discovery_period: float = 0.5, chunk_size: int = 1 << 20,
           compression: str = 'zstd', flush_period: float = 5.0,
           namespace: str | None = None, ready_event: threading.Event | None = None,
           use_sim_time: bool = False, max_message_size: int = 64 << 20,
           diagnostics_period: float = 1.0) -> RecordSummary:
    """Record into a bag in this process until told to stop (no signal handling).

    Args:
        topics: topics to record; empty = all discovered.
        output: bag directory (must not exist or be empty).
        context: an initialised rclpy Context; None = a private context initialised here
            (ROS_DOMAIN_ID from the environment) and shut down at the end.
        stop_event: recording ends when it is set.
        duration: recording ends after this many seconds of wall time (None = no limit).
        discovery_period: [s].
        chunk_size: [bytes].
        compression: 'zstd', 'lz4' or 'none'.
        flush_period: [s], 0 = only full chunks.
        namespace: node namespace (relative topic names resolve in it).
        ready_event: set once the recorder node exists and discovered the graph once.
        use_sim_time: stamp messages with /clock time.
        max_message_size: larger serialized messages are counted, not recorded [bytes].
        diagnostics_period: period of the /diagnostics status [s].

    Returns:
        The bag directory and its counts.

    Raises:
        RecorderConfigError: the output cannot be used.
        ValueError: neither stop_event nor duration given.
    """
    if stop_event is None and duration is None:
        raise ValueError('record() needs a stop_event or a duration, got neither')
    own_context = context is None
    if own_context:
        context = rclpy.context.Context()
        rclpy.init(args=[], context=context)
    overrides = [
        Parameter('output', value=str(output)),
        Parameter('discovery_period', value=float(discovery_period)),
        Parameter('chunk_size', value=int(chunk_size)),
        Parameter('compression', value=str(compression)),
        Parameter('flush_period', value=float(flush_period)),
        Parameter('use_sim_time', value=bool(use_sim_time)),
        Parameter('max_message_size', value=int(max_message_size)),
        Parameter('diagnostics_period', value=float(diagnostics_period)),
    ]
    if topics:
        overrides.append(Parameter('topics', value=[str(topic) for topic in topics]))
    node = None
    executor = SingleThreadedExecutor(context=context)
    try:
        kwargs = {'context': context, 'parameter_overrides': overrides}
        if namespace:
            kwargs['namespace'] = namespace
        node = RecorderNode(**kwargs)
        executor.add_node(node)
        if ready_event is not None:
            ready_event.set()
        deadline = None if duration is None else time.monotonic() + float(duration)
        while context.ok():
            if stop_event is not None and stop_event.is_set():
                break
            if deadline is not None and time.monotonic() >= deadline:
                break
            executor.spin_once(timeout_sec=0.05)
        node.close()
        return RecordSummary(
            bag_dir=node.writer.bag_dir, message_count=node.writer.message_count,
            lost_count=node.writer.lost_count,
            topic_counts={name: record.message_count
                          for name, record in node.writer.topics.items()})
    finally:
        if node is not None:
            node.close()
            executor.remove_node(node)
            node.destroy_node()
        executor.shutdown(timeout_sec=1.0)
        if own_context:
            rclpy.try_shutdown(context=context)


def drain(executor, node: RecorderNode, *, quiet: float = 0.1, limit: float = 30.0) -> None:
    """Keep writing what is already queued after a stop request.

    A recorder never holds the loop up, so it may lag the run by many messages when the
    run ends; they sit in the subscriptions' queues and in the writers' reliable histories.
    Spin until nothing new arrived for ``quiet`` seconds (at most ``limit``).
    """
    deadline = time.monotonic() + limit
    last_count, last_change = node.writer.message_count, time.monotonic()
    while time.monotonic() < deadline and time.monotonic() - last_change < quiet:
        executor.spin_once(timeout_sec=0.05)
        if node.writer.message_count != last_count:
            last_count, last_change = node.writer.message_count, time.monotonic()


def main(args=None) -> int:
    """Run the recorder until SIGINT or SIGTERM, drain its queues, close the bag; returns the
    exit code (0; 2 when it cannot start, e.g. an existing bag or an invalid parameter)."""
    return run_node(RecorderNode, NODE_NAME, args)


if __name__ == '__main__':
    sys.exit(main())
