"""Bag player: republish a rosbag2 MCAP bag with its original timing (``crosshead play``).

For machines without ``ros2 bag play``. Messages go out as the raw CDR bytes of the bag
(``Publisher.publish(bytes)``), in log-time order, each at its log time relative to the
first message divided by ``rate``. Each topic's publisher offers the QoS its recorded
publishers offered when they all agreed (rosbag2's rule), so a latched ``trajectory`` is
latched again and ``/clock`` stays best effort; otherwise it offers the default
(reliable, volatile).

Bags that a killed recorder left without summary are played up to their last complete
chunk (:class:`~crosshead_bringup.bag_recover.RecordScan`), and ``crosshead play`` says so;
the bag is not modified. A topic whose message type is not installed here is left out with
a message (an error when it was asked for by name). A bare ``.mcap`` file (without
metadata.yaml) is accepted as well.
"""

from __future__ import annotations

import argparse
import dataclasses
import signal
import sys
import threading
import time
from collections.abc import Iterator, Sequence
from pathlib import Path

from crosshead_bringup.bag_recover import BagRecoveryError, RecordScan, inspect_bag, locate_bag
from crosshead_bringup.bag_writer import INFINITE_DURATION_NS, BagWriterError, OfferedQos, parse_offered_qos_profiles


class BagPlayError(ValueError):
    """The bag cannot be played as asked (missing, not a bag, unknown topic, bad rate)."""


@dataclasses.dataclass(frozen=True)
class BagTopic:
    """One topic of a bag."""

    name: str
    type_name: str
    offered_qos_profiles: tuple[OfferedQos, ...]
    message_count: int


@dataclasses.dataclass(frozen=True)
class BagMessage:
    """One message of a bag: topic, CDR bytes and log time [ns]."""

    topic: str
    data: bytes
    log_time_ns: int


def bag_files(bag) -> list[Path]:
    """The MCAP files of a bag directory (from metadata.yaml), or the file itself.

    Raises:
        BagPlayError: nothing to read there.
    """
    bag = Path(bag)
    if bag.is_file():
        if bag.suffix != '.mcap':
            raise BagPlayError(f'{bag} is a file but not an .mcap file')
        return [bag]
    if not bag.is_dir():
        raise BagPlayError(f'bag {bag} does not exist')
    try:
        return list(locate_bag(bag).files)
    except BagRecoveryError as error:
        raise BagPlayError(str(error)) from None


def _summary(path: Path):
    """The MCAP summary of a file, or None when it has none (killed recorder)."""
    from mcap.reader import make_reader

    try:
        with open(path, 'rb') as handle:
            summary = make_reader(handle).get_summary()
    except Exception:  # noqa: BLE001 - a damaged tail means: read linearly
        return None
    return summary if summary is not None and summary.chunk_indexes else None


def _records(path: Path, *, keep_messages: bool = True):
    """(schemas, channels, messages, counts by channel) of the intact part of one MCAP file.

    Messages sorted by log time; an empty list unless keep_messages.
    """
    from mcap.records import Channel, Message, Schema

    schemas, channels, messages, counts = {}, {}, [], {}
    for record in RecordScan(path):
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            channels[record.id] = record
        elif isinstance(record, Message):
            counts[record.channel_id] = counts.get(record.channel_id, 0) + 1
            if keep_messages:
                messages.append(record)
    messages.sort(key=lambda message: message.log_time)
    return schemas, channels, messages, counts


def read_bag_topics(bag) -> dict[str, BagTopic]:
    """The topics of a bag with their types, offered QoS and message counts.

    Raises:
        BagPlayError: the bag cannot be read.
    """
    topics: dict[str, BagTopic] = {}
    counts: dict[str, int] = {}
    for path in bag_files(bag):
        summary = _summary(path)
        if summary is not None:
            schemas, channels = summary.schemas, summary.channels
            channel_counts = dict(summary.statistics.channel_message_counts) \
                if summary.statistics is not None else {}
        else:
            schemas, channels, _, channel_counts = _records(path, keep_messages=False)
        for channel_id, count in channel_counts.items():
            channel = channels.get(channel_id)
            if channel is not None:
                counts[channel.topic] = counts.get(channel.topic, 0) + count
        for channel in channels.values():
            schema = schemas.get(channel.schema_id)
            if schema is None or channel.topic in topics:
                continue
            try:
                offered = tuple(parse_offered_qos_profiles(
                    dict(channel.metadata).get('offered_qos_profiles', '')))
            except BagWriterError:
                offered = ()
            topics[channel.topic] = BagTopic(channel.topic, schema.name, offered, 0)
    return {name: dataclasses.replace(topic, message_count=counts.get(name, 0))
            for name, topic in topics.items()}


def iter_bag_messages(bag, topics: Sequence[str] | None = None) -> Iterator[BagMessage]:
    """Yield a bag's messages in log-time order (file by file, as rosbag2 splits them).

    A file with a summary is read chunk by chunk through its index; one without (a killed
    recorder) is read linearly up to its last complete chunk.

    Raises:
        BagPlayError: a chunk of an indexed file is damaged (after the messages before it).
    """
    from mcap.reader import make_reader

    wanted = None if topics is None else set(topics)
    for path in bag_files(bag):
        if _summary(path) is not None:
            with open(path, 'rb') as handle:
                reader = make_reader(handle, validate_crcs=True)
                messages = reader.iter_messages(
                    topics=None if wanted is None else sorted(wanted), log_time_order=True)
                while True:
                    try:
                        _, channel, message = next(messages)
                    except StopIteration:
                        break
                    except Exception as error:  # noqa: BLE001 - any reader error is damage
                        raise BagPlayError(f'{path} is damaged: {type(error).__name__}: '
                                           f'{error}') from None
                    yield BagMessage(channel.topic, bytes(message.data), message.log_time)
        else:
            _, channels, messages, _ = _records(path)
            for message in messages:
                channel = channels.get(message.channel_id)
                if channel is not None and (wanted is None or channel.topic in wanted):
                    yield BagMessage(channel.topic, bytes(message.data), message.log_time)


def playback_qos(offered: Sequence[OfferedQos], depth: int = 10):
    """The QoS to offer when republishing a topic (rosbag2's adaptation of recorded offers).

    If every recorded publisher offered the same reliability, durability, deadline and
    liveliness, offer that with keep-last ``depth``; otherwise (or with no record) the
    default: reliable, volatile.
    """
    from rclpy.duration import Duration
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, LivelinessPolicy, QoSProfile, ReliabilityPolicy

    profile = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth)
    if not offered:
        return profile

    def key(qos: OfferedQos):
        return (qos.reliability, qos.durability, qos.deadline_ns, qos.liveliness,
                qos.liveliness_lease_duration_ns)

    if len({key(qos) for qos in offered}) != 1:
        return profile
    first = offered[0]
    if first.reliability in ('reliable', 'best_effort'):
        profile.reliability = ReliabilityPolicy[first.reliability.upper()]
    if first.durability in ('transient_local', 'volatile'):
        profile.durability = DurabilityPolicy[first.durability.upper()]
    if first.liveliness in ('automatic', 'manual_by_topic'):
        profile.liveliness = LivelinessPolicy[first.liveliness.upper()]
    # Infinite (and zero = unspecified) durations stay the rmw default.
    if 0 < first.deadline_ns < INFINITE_DURATION_NS:
        profile.deadline = Duration(nanoseconds=first.deadline_ns)
    if 0 < first.lifespan_ns < INFINITE_DURATION_NS:
        profile.lifespan = Duration(nanoseconds=first.lifespan_ns)
    if 0 < first.liveliness_lease_duration_ns < INFINITE_DURATION_NS:
        profile.liveliness_lease_duration = Duration(
            nanoseconds=first.liveliness_lease_duration_ns)
    return profile


@dataclasses.dataclass(frozen=True)
class PlayResult:
    """What a playback did."""

    published: dict[str, int]
    passes: int
    stopped: bool
    elapsed_s: float

    @property
    def message_count(self) -> int:
        """Messages published over all topics and passes."""
        return sum(self.published.values())


class BagPlayer:
    """Publishers for the topics of a bag on a node, and the timed playback.

    Args:
        node: an rclpy node; the publishers are created on it.
        bag: bag directory or .mcap file.
        topics: absolute topic names to play; None = all whose type is installed (the
            others are listed in :attr:`skipped_topics`).
        queue_depth: keep-last depth of the publishers.

    Raises:
        BagPlayError: the bag cannot be read, a requested topic is not in it, or the type
            of a requested topic is not installed.
    """

    def __init__(self, node, bag, *, topics: Sequence[str] | None = None,
                 queue_depth: int = 10):
        from crosshead_bringup.message_definitions import MessageDefinitionError
        from crosshead_bringup.recorder_node import message_class

        self.bag = Path(bag)
        self.node = node
        available = read_bag_topics(self.bag)
        if topics is not None:
            missing = sorted(set(topics) - set(available))
            if missing:
                raise BagPlayError(f'topic(s) {missing} not in bag {self.bag}; '
                                   f'it has {sorted(available)}')
            selected = {name: available[name] for name in topics}
        else:
            selected = available
        self.publishers = {}
        self.skipped_topics: dict[str, str] = {}
        for name, topic in sorted(selected.items()):
            try:
                msg_type = message_class(topic.type_name)
            except MessageDefinitionError as error:
                if topics is not None:
                    raise BagPlayError(f'cannot play {name}: {error}') from None
                self.skipped_topics[name] = str(error)
                continue
            self.publishers[name] = node.create_publisher(
                msg_type, name, playback_qos(topic.offered_qos_profiles, queue_depth))
        self.topics = {name: selected[name] for name in self.publishers}

    def wait_for_subscribers(self, timeout_sec: float, topics: Sequence[str] | None = None,
                             stop_event: threading.Event | None = None) -> bool:
        """Wait until every publisher (or those of ``topics``) has a subscription.

        Returns:
            True if all matched within timeout_sec [s].
        """
        names = list(self.publishers) if topics is None else list(topics)
        deadline = time.monotonic() + timeout_sec
        while True:
            if all(self.publishers[name].get_subscription_count() > 0 for name in names):
                return True
            if time.monotonic() >= deadline or (stop_event is not None and stop_event.is_set()):
                return False
            time.sleep(0.02)

    def play(self, *, rate: float = 1.0, loop: bool = False,
             stop_event: threading.Event | None = None) -> PlayResult:
        """Publish the bag's messages with their original spacing divided by ``rate``.

        Args:
            rate: playback speed factor, > 0 (2.0 = twice as fast).
            loop: start again after the last message until stop_event is set.
            stop_event: ends the playback early when set.

        Raises:
            BagPlayError: rate is not a positive finite number.
        """
        if not (isinstance(rate, (int, float)) and 0.0 < float(rate) < float('inf')):
            raise BagPlayError(f'rate must be a positive number, got {rate!r}')
        stop_event = stop_event or threading.Event()
        published = {name: 0 for name in self.publishers}
        started = time.monotonic()
        passes = 0
        while not stop_event.is_set():
            passes += 1
            pass_start = time.monotonic()
            first_ns = None
            sent_this_pass = 0
            for message in iter_bag_messages(self.bag, topics=list(self.publishers)):
                if first_ns is None:
                    first_ns = message.log_time_ns
                due = pass_start + (message.log_time_ns - first_ns) * 1e-9 / rate
                delay = due - time.monotonic()
                if delay > 0.0 and stop_event.wait(delay):
                    break
                self.publishers[message.topic].publish(message.data)
                published[message.topic] += 1
                sent_this_pass += 1
            if not loop or sent_this_pass == 0:
                break
        # reliable readers acknowledge the last messages before the caller may exit: they would
        # otherwise die with this process's writer history
        from rclpy.duration import Duration
        for publisher in self.publishers.values():
            publisher.wait_for_all_acked(Duration(seconds=2.0))
        return PlayResult(published=published, passes=passes, stopped=stop_event.is_set(),
                          elapsed_s=time.monotonic() - started)


def play_bag(bag, *, node, rate: float = 1.0, topics: Sequence[str] | None = None,
             loop: bool = False, stop_event: threading.Event | None = None,
             wait_for_subscribers_s: float = 0.0) -> PlayResult:
    """Republish a bag on ``node`` with its original timing.

    Args:
        bag: bag directory or .mcap file.
        node: rclpy node to publish from (it need not be spun).
        rate: speed factor, > 0.
        topics: absolute topic names to play; None = all.
        loop: repeat until stop_event is set.
        stop_event: ends playback when set.
        wait_for_subscribers_s: first wait up to this long [s] for every publisher to
            match a subscription (messages sent before discovery would be lost).

    Raises:
        BagPlayError: see :class:`BagPlayer` and :meth:`BagPlayer.play`.
    """
    player = BagPlayer(node, bag, topics=topics)
    if wait_for_subscribers_s > 0.0:
        player.wait_for_subscribers(wait_for_subscribers_s, stop_event=stop_event)
    return player.play(rate=rate, loop=loop, stop_event=stop_event)


# ----------------------------------------------------------------------------- CLI

def add_play_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the arguments of ``crosshead play`` to a parser."""
    parser.add_argument('bag', help='bag directory (metadata.yaml + .mcap) or an .mcap file')
    parser.add_argument('--rate', type=float, default=1.0,
                        help='playback speed factor (default 1.0; 2.0 = twice as fast)')
    parser.add_argument('--topics', nargs='+', metavar='TOPIC', default=None,
                        help='play only these topics (absolute names)')
    parser.add_argument('--loop', action='store_true', help='repeat until Ctrl-C')
    parser.add_argument('--delay', type=float, default=0.5, metavar='S',
                        help='wait this long [s] before the first message, for discovery '
                             '(default 0.5)')
    parser.add_argument('--wait-for-subscribers', type=float, default=0.0, metavar='S',
                        help='also wait up to S seconds until every topic has a subscriber')
    return parser


def run_play(args: argparse.Namespace) -> int:
    """Run ``crosshead play`` with parsed arguments; returns the exit code.

    0 played, 1 the bag turned out damaged while playing, 2 bad arguments or a bag that
    cannot be played.
    """
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    if not args.rate > 0.0 or args.rate == float('inf'):
        print(f'crosshead play: --rate must be a positive number, got {args.rate}',
              file=sys.stderr)
        return 2
    if args.delay < 0.0:
        print(f'crosshead play: --delay must be >= 0 s, got {args.delay}', file=sys.stderr)
        return 2
    stop = threading.Event()
    previous = {}
    if threading.current_thread() is threading.main_thread():
        for sig in (signal.SIGINT, signal.SIGTERM):
            previous[sig] = signal.signal(sig, lambda *_: stop.set())
    context = rclpy.context.Context()
    rclpy.init(args=[], context=context, signal_handler_options=SignalHandlerOptions.NO)
    node = None
    try:
        node = rclpy.create_node('crosshead_player', context=context)
        try:
            inspection = None if Path(args.bag).is_file() else inspect_bag(args.bag)
            player = BagPlayer(node, args.bag, topics=args.topics)
        except (BagPlayError, BagRecoveryError) as error:
            print(f'crosshead play: {error}', file=sys.stderr)
            return 2
        total = sum(topic.message_count for topic in player.topics.values())
        if inspection is not None and inspection.unfinished_files:
            print(f'crosshead play: bag {args.bag} is {inspection.describe()}; playing the '
                  f'{total} message(s) of its complete chunks; the bag is unchanged',
                  file=sys.stderr, flush=True)
        for name, reason in sorted(player.skipped_topics.items()):
            print(f'crosshead play: not playing {name}: {reason}', file=sys.stderr, flush=True)
        print(f'playing {args.bag}: {total} message(s) on {len(player.topics)} topic(s) '
              f'at rate {args.rate:g}', flush=True)
        if args.wait_for_subscribers > 0.0:
            player.wait_for_subscribers(args.wait_for_subscribers, stop_event=stop)
        if args.delay > 0.0:
            stop.wait(args.delay)
        try:
            result = player.play(rate=args.rate, loop=args.loop, stop_event=stop)
        except BagPlayError as error:
            print(f'crosshead play: {error}', file=sys.stderr)
            return 1
        print(f'published {result.message_count} message(s) in {result.elapsed_s:.2f} s'
              f'{" (stopped)" if result.stopped else ""}', flush=True)
        return 0
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown(context=context)
        for sig, handler in previous.items():
            signal.signal(sig, handler)


def main(argv: Sequence[str] | None = None) -> int:
    """``python -m crosshead_bringup.player BAG [--rate R] [--topics ...]``."""
    parser = add_play_arguments(argparse.ArgumentParser(
        prog='crosshead play', description='Republish a rosbag2 MCAP bag with its timing.'))
    return run_play(parser.parse_args(argv))


if __name__ == '__main__':
    sys.exit(main())
