"""A rosbag2 bag writer (MCAP storage) that needs no rclpy and survives being killed.

The bag is the directory rosbag2 (Jazzy) writes: ``<name>/<name>_0.mcap`` and
``<name>/metadata.yaml``, with ``name`` the directory's base name.

- MCAP: profile ``ros2``; one schema per message type in ``ros2msg`` encoding
  (:func:`~crosshead_bringup.message_definitions.full_message_definition`); one channel per
  topic with message encoding ``cdr`` and the channel metadata rosbag2 writes,
  ``offered_qos_profiles`` (a YAML string, see :func:`dump_offered_qos_profiles`) and
  ``topic_type_hash``; chunked (1 MiB by default) and zstd compressed; message index,
  statistics and summary at close, and a ``rosbag2`` metadata record holding
  ``serialized_metadata`` as rosbag2 does.
- metadata.yaml: rosbag2 metadata version 9 as Jazzy writes it (``offered_qos_profiles`` a
  YAML sequence of maps with string policy names, ``type_description_hash`` per topic,
  ``ros_distro``). A provisional file is written at open and rewritten after every completed
  chunk, so after a hard kill it describes the messages that are on disk in complete chunks
  (one chunk fewer when the kill came between a chunk and the rewrite);
  :func:`crosshead_bringup.bag_recover.recover_bag` then rewrites the MCAP with a summary.
- Times: log time and publish time are both the receive time in nanoseconds, as rosbag2's
  recorder stores them when the middleware gives no source timestamp.
- The MCAP file carries an exclusive advisory lock (flock) while it is written, so that a
  bag still being recorded is told apart from one whose recorder died.
"""

from __future__ import annotations

import dataclasses
import fcntl
import os
import threading
import time
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import yaml

from crosshead_bringup.message_definitions import full_message_definition, normalise_type_name, type_description_hash

#: rosbag2 metadata version that ROS 2 Jazzy writes.
METADATA_VERSION = 9
#: rosbag2's MCAP storage identifier.
STORAGE_IDENTIFIER = 'mcap'
#: The value rosbag2 puts in ``ros_distro``.
ROS_DISTRO = 'jazzy'
#: RMW_DURATION_INFINITE as rosbag2 serialises it: sec and nsec of INT64_MAX nanoseconds.
INFINITE_DURATION_NS = 2**63 - 1

_HISTORY = ('system_default', 'keep_last', 'keep_all', 'unknown')
_RELIABILITY = ('system_default', 'reliable', 'best_effort', 'unknown', 'best_available')
_DURABILITY = ('system_default', 'transient_local', 'volatile', 'unknown', 'best_available')
_LIVELINESS = ('system_default', 'automatic', 'manual_by_node', 'manual_by_topic', 'unknown',
               'best_available')
_COMPRESSIONS = ('zstd', 'lz4', 'none')


class BagWriterError(RuntimeError):
    """The bag cannot be created or written as asked."""


def _policy_name(value, names: Sequence[str], field: str) -> str:
    """Return a policy's rosbag2 v9 name from an int (rmw enum value) or a name."""
    if isinstance(value, str):
        name = value.strip().lower()
        if name in names:
            return name
        raise BagWriterError(f'QoS {field} must be one of {list(names)}, got {value!r}')
    number = int(value)
    if 0 <= number < len(names):
        return names[number]
    raise BagWriterError(f'QoS {field} must be an rmw enum value 0..{len(names) - 1}, '
                         f'got {value!r}')


def _duration_dict(nanoseconds: int) -> dict:
    return {'sec': nanoseconds // 1_000_000_000, 'nsec': nanoseconds % 1_000_000_000}


def _duration_ns(value: Mapping) -> int:
    return int(value['sec']) * 1_000_000_000 + int(value['nsec'])


@dataclasses.dataclass(frozen=True)
class OfferedQos:
    """One publisher's offered QoS profile in the form a bag stores it.

    Policy names are rosbag2's version 9 strings (rmw ``*_policy_to_str``): history
    'keep_last' | 'keep_all' | 'system_default' | 'unknown', reliability 'reliable' |
    'best_effort' | ..., durability 'transient_local' | 'volatile' | ..., liveliness
    'automatic' | 'manual_by_topic' | .... Durations in nanoseconds, INT64_MAX = infinite.
    """

    history: str = 'unknown'
    depth: int = 0
    reliability: str = 'reliable'
    durability: str = 'volatile'
    deadline_ns: int = INFINITE_DURATION_NS
    lifespan_ns: int = INFINITE_DURATION_NS
    liveliness: str = 'automatic'
    liveliness_lease_duration_ns: int = INFINITE_DURATION_NS
    avoid_ros_namespace_conventions: bool = False

    def __post_init__(self):
        object.__setattr__(self, 'history', _policy_name(self.history, _HISTORY, 'history'))
        object.__setattr__(self, 'reliability',
                           _policy_name(self.reliability, _RELIABILITY, 'reliability'))
        object.__setattr__(self, 'durability',
                           _policy_name(self.durability, _DURABILITY, 'durability'))
        object.__setattr__(self, 'liveliness',
                           _policy_name(self.liveliness, _LIVELINESS, 'liveliness'))
        for field in ('depth', 'deadline_ns', 'lifespan_ns', 'liveliness_lease_duration_ns'):
            value = getattr(self, field)
            if int(value) < 0:
                raise BagWriterError(f'QoS {field} must be >= 0, got {value!r}')
            object.__setattr__(self, field, int(value))

    def to_rosbag2(self) -> dict:
        """Return the map rosbag2 v9 writes for this profile (its key order)."""
        return {
            'history': self.history,
            'depth': self.depth,
            'reliability': self.reliability,
            'durability': self.durability,
            'deadline': _duration_dict(self.deadline_ns),
            'lifespan': _duration_dict(self.lifespan_ns),
            'liveliness': self.liveliness,
            'liveliness_lease_duration': _duration_dict(self.liveliness_lease_duration_ns),
            'avoid_ros_namespace_conventions': self.avoid_ros_namespace_conventions,
        }

    @classmethod
    def from_rosbag2(cls, item: Mapping) -> OfferedQos:
        """Build a profile from a rosbag2 map (v9 names or the integers of v8 and older).

        Raises:
            BagWriterError: a key is missing or a value is out of range.
        """
        try:
            return cls(
                history=item['history'],
                depth=int(item['depth']),
                reliability=item['reliability'],
                durability=item['durability'],
                deadline_ns=_duration_ns(item['deadline']),
                lifespan_ns=_duration_ns(item['lifespan']),
                liveliness=item['liveliness'],
                liveliness_lease_duration_ns=_duration_ns(item['liveliness_lease_duration']),
                avoid_ros_namespace_conventions=bool(item['avoid_ros_namespace_conventions']),
            )
        except (KeyError, TypeError, ValueError) as error:
            raise BagWriterError(f'offered QoS profile {dict(item)!r} is incomplete or '
                                 f'malformed: {error!r}') from None


def dump_offered_qos_profiles(profiles: Iterable[OfferedQos]) -> str:
    """Serialise profiles as the YAML string rosbag2 puts in the MCAP channel metadata.

    Returns:
        A block-style YAML sequence of maps ('[]' for no profile, as yaml-cpp dumps it).
    """
    items = [profile.to_rosbag2() for profile in profiles]
    if not items:
        return '[]'
    return yaml.safe_dump(items, sort_keys=False, default_flow_style=False).rstrip('\n')


def parse_offered_qos_profiles(text) -> list[OfferedQos]:
    """Parse offered QoS profiles from a channel's YAML string or a metadata.yaml list.

    Args:
        text: the YAML string, an already parsed list, '' or None.

    Raises:
        BagWriterError: the YAML is malformed or a profile is incomplete.
    """
    if text is None or text == '':
        return []
    if isinstance(text, str):
        try:
            items = yaml.safe_load(text)
        except yaml.YAMLError as error:
            raise BagWriterError(f'offered_qos_profiles is not valid YAML: {error}') from None
    else:
        items = text
    if items is None:
        return []
    if not isinstance(items, list):
        raise BagWriterError(f'offered_qos_profiles must be a YAML list, got {type(items)}')
    return [OfferedQos.from_rosbag2(item) for item in items]


@dataclasses.dataclass
class TopicRecord:
    """What the writer knows about one recorded topic."""

    name: str
    type_name: str
    offered_qos_profiles: tuple[OfferedQos, ...]
    type_hash: str
    channel_id: int
    message_count: int = 0


class _CountingStream:
    """A write-only stream that knows its position without asking the OS.

    The MCAP writer only calls write, tell and flush. A growing position after a call to
    the writer means a chunk went out.
    """

    def __init__(self, file):
        self._file = file
        self.position = 0

    def write(self, data) -> int:
        written = self._file.write(data)
        self.position += len(data)
        return written

    def tell(self) -> int:
        return self.position

    def flush(self) -> None:
        self._file.flush()


def write_text_atomically(path: Path, text: str) -> None:
    """Write a text file so that it is either the old or the new file, never half of one.

    The text goes to ``<path>.tmp``, is synced to disk and then renamed over ``path``.
    """
    temporary = path.with_name(path.name + '.tmp')
    with open(temporary, 'w', encoding='utf-8') as handle:
        handle.write(text)
        handle.flush()
        os.fsync(handle.fileno())
    os.replace(temporary, path)


class BagWriter:
    """Writes a rosbag2 bag directory with one MCAP file.

    Thread-safe: :meth:`write` may be called from subscription callbacks while a timer
    calls :meth:`flush`.

    Args:
        bag_dir: the bag directory; created, must not exist or be empty.
        chunk_size: uncompressed MCAP chunk size [bytes] above which a chunk is closed,
            compressed and written (and metadata.yaml refreshed); >= 1.
        compression: 'zstd' (default), 'lz4' or 'none'.
        library: the MCAP header's library string.

    Raises:
        BagWriterError: the directory exists and is not empty, or an argument is invalid.
    """

    def __init__(self, bag_dir, *, chunk_size: int = 1 << 20, compression: str = 'zstd',
                 library: str = 'crosshead_bringup'):
        from mcap.writer import CompressionType, Writer

        if int(chunk_size) < 1:
            raise BagWriterError(f'chunk_size must be >= 1 byte, got {chunk_size!r}')
        if compression not in _COMPRESSIONS:
            raise BagWriterError(
                f'compression must be one of {list(_COMPRESSIONS)}, got {compression!r}')
        self.bag_dir = Path(bag_dir)
        if self.bag_dir.exists():
            if not self.bag_dir.is_dir():
                raise BagWriterError(f'bag output {self.bag_dir} exists and is not a directory')
            if any(self.bag_dir.iterdir()):
                raise BagWriterError(
                    f'bag output {self.bag_dir} already exists and is not empty; '
                    'choose a new directory')
        name = self.bag_dir.resolve().name
        if not name:
            raise BagWriterError(f'bag output {bag_dir!r} has no directory name')
        self.bag_dir.mkdir(parents=True, exist_ok=True)
        self.mcap_name = f'{name}_0.mcap'
        self.mcap_path = self.bag_dir / self.mcap_name
        self.metadata_path = self.bag_dir / 'metadata.yaml'
        self.compression = compression
        self.chunk_size = int(chunk_size)

        self._lock = threading.RLock()
        self._topics: dict[str, TopicRecord] = {}
        self._schema_ids: dict[str, int] = {}
        self._message_count = 0
        self._lost_count = 0
        self._lost_by_topic: dict[str, int] = {}
        self._start_ns: int | None = None
        self._end_ns: int | None = None
        self._chunks_written = 0
        self._closed = False
        self.last_error = ''
        # What is on disk in complete chunks: the provisional metadata.yaml describes it.
        self._flushed_counts: dict[str, int] = {}
        self._flushed_start_ns: int | None = None
        self._flushed_end_ns: int | None = None

        self._file = open(self.mcap_path, 'wb')
        # Held while the file is written: tools that rewrite a bag (bag_recover) see that it
        # is still being recorded. The kernel drops the lock when the process dies.
        fcntl.flock(self._file.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        self._stream = _CountingStream(self._file)
        compression_type = {'zstd': CompressionType.ZSTD, 'lz4': CompressionType.LZ4,
                            'none': CompressionType.NONE}[compression]
        self._writer = Writer(self._stream, chunk_size=self.chunk_size,
                              compression=compression_type)
        self._writer.start(profile='ros2', library=library)
        self._synced_position = self._stream.position
        self._file.flush()
        self._write_metadata(final=False)

    # ------------------------------------------------------------------ topics

    def add_topic(self, name: str, type_name: str,
                  offered_qos_profiles: Iterable[OfferedQos] = (), *,
                  definition: str | None = None, type_hash: str | None = None) -> TopicRecord:
        """Register a topic (one MCAP channel) before its first message.

        Args:
            name: absolute topic name, e.g. '/crosshead/joint_states'.
            type_name: message type, 'pkg/msg/Type'.
            offered_qos_profiles: the QoS profiles its publishers offered.
            definition: ros2msg schema text; by default built from the installed .msg files.
            type_hash: RIHS01 hash; by default read from the installed type description.

        Returns:
            The topic's record (a registered topic is returned unchanged).

        Raises:
            BagWriterError: the writer is closed, or the topic exists with another type.
            MessageDefinitionError: the type's definition is not installed.
        """
        type_name = normalise_type_name(type_name)
        with self._lock:
            if self._closed:
                raise BagWriterError(f'cannot add topic {name!r}: the bag is closed')
            existing = self._topics.get(name)
            if existing is not None:
                if existing.type_name != type_name:
                    raise BagWriterError(
                        f'topic {name!r} is recorded as {existing.type_name}, '
                        f'cannot add it again as {type_name}')
                return existing
            profiles = tuple(offered_qos_profiles)
            if type_hash is None:
                type_hash = type_description_hash(type_name)
            schema_id = self._schema_ids.get(type_name)
            if schema_id is None:
                text = full_message_definition(type_name) if definition is None else definition
                schema_id = self._writer.register_schema(
                    name=type_name, encoding='ros2msg', data=text.encode('utf-8'))
                self._schema_ids[type_name] = schema_id
            channel_id = self._writer.register_channel(
                topic=name, message_encoding='cdr', schema_id=schema_id,
                metadata={'offered_qos_profiles': dump_offered_qos_profiles(profiles),
                          'topic_type_hash': type_hash})
            record = TopicRecord(name=name, type_name=type_name,
                                 offered_qos_profiles=profiles, type_hash=type_hash,
                                 channel_id=channel_id)
            self._topics[name] = record
            return record

    @property
    def topics(self) -> dict[str, TopicRecord]:
        """The registered topics by name (a copy)."""
        with self._lock:
            return dict(self._topics)

    # ---------------------------------------------------------------- messages

    def write(self, topic: str, data: bytes, log_time_ns: int,
              publish_time_ns: int | None = None) -> bool:
        """Append one serialized message.

        A message that cannot be kept (unknown topic, closed bag, negative time, an OS error
        while writing) is counted in :attr:`lost_count` instead of raising, so a recorder
        callback never dies on it.

        Args:
            topic: a topic registered with :meth:`add_topic`.
            data: the CDR bytes as received.
            log_time_ns: receive time [ns].
            publish_time_ns: publish time [ns]; defaults to log_time_ns.

        Returns:
            True if the message is in the bag (possibly still in the open chunk).
        """
        with self._lock:
            record = self._topics.get(topic)
            if record is None or self._closed or log_time_ns < 0:
                self._count_lost(topic)
                return False
            if publish_time_ns is None:
                publish_time_ns = log_time_ns
            try:
                self._writer.add_message(channel_id=record.channel_id, log_time=log_time_ns,
                                         data=bytes(data), publish_time=publish_time_ns,
                                         sequence=record.message_count)
            except (OSError, ValueError) as error:
                self._count_lost(topic)
                self.last_error = f'{type(error).__name__}: {error}'
                return False
            record.message_count += 1
            self._message_count += 1
            self._start_ns = log_time_ns if self._start_ns is None else min(self._start_ns,
                                                                            log_time_ns)
            self._end_ns = log_time_ns if self._end_ns is None else max(self._end_ns,
                                                                        log_time_ns)
            if self._stream.position != self._synced_position:
                # The writer just emitted a complete chunk: hand it to the OS and describe it.
                self._chunks_written += 1
                self._sync_to_disk()
            return True

    def _count_lost(self, topic: str) -> None:
        self._lost_count += 1
        self._lost_by_topic[topic] = self._lost_by_topic.get(topic, 0) + 1

    def _sync_to_disk(self) -> None:
        self._file.flush()
        self._synced_position = self._stream.position
        self._flushed_counts = {name: record.message_count
                                for name, record in self._topics.items()}
        self._flushed_start_ns = self._start_ns
        self._flushed_end_ns = self._end_ns
        self._write_metadata(final=False)

    def flush(self) -> None:
        """Close the chunk in progress, write it out and refresh metadata.yaml.

        Bounds what a hard kill can lose to what arrived since the last flush. Compression
        works per chunk, so flushing very often costs compression ratio.
        """
        with self._lock:
            if self._closed:
                return
            before = self._stream.position
            self._writer.flush()
            if self._stream.position != before:
                self._chunks_written += 1
            self._sync_to_disk()

    def close(self) -> None:
        """Finish the MCAP (last chunk, indexes, summary) and write the final metadata.yaml.

        Safe to call more than once.
        """
        with self._lock:
            if self._closed:
                return
            self._closed = True
            self._writer.add_metadata(*rosbag2_metadata_record(self._metadata(final=True)))
            self._writer.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
            self._file.close()
            self._write_metadata(final=True)

    def __enter__(self) -> BagWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # -------------------------------------------------------------- statistics

    @property
    def message_count(self) -> int:
        """Messages written (including those still in the open chunk)."""
        return self._message_count

    @property
    def lost_count(self) -> int:
        """Messages that could not be kept."""
        return self._lost_count

    @property
    def lost_by_topic(self) -> dict[str, int]:
        """Messages that could not be kept, by topic (a copy)."""
        with self._lock:
            return dict(self._lost_by_topic)

    def count_lost(self, topic: str, count: int = 1) -> None:
        """Count messages lost before they reached the writer (e.g. by the middleware)."""
        with self._lock:
            for _ in range(max(0, int(count))):
                self._count_lost(topic)

    @property
    def bytes_written(self) -> int:
        """Bytes handed to the file so far."""
        return self._stream.position

    @property
    def chunks_written(self) -> int:
        """Complete chunks written so far."""
        return self._chunks_written

    @property
    def closed(self) -> bool:
        """True once :meth:`close` ran."""
        return self._closed

    # ---------------------------------------------------------------- metadata

    def _metadata(self, *, final: bool) -> dict:
        if final:
            counts = {name: record.message_count for name, record in self._topics.items()}
            start, end = self._start_ns, self._end_ns
        else:
            counts = {name: self._flushed_counts.get(name, 0) for name in self._topics}
            start, end = self._flushed_start_ns, self._flushed_end_ns
        total = sum(counts.values())
        starting_time = start if (start is not None and total) else 0
        duration = (end - start) if (start is not None and end is not None and total) else 0
        return build_metadata(
            topics=list(self._topics.values()), counts=counts,
            files=[StorageFileInfo(self.mcap_name, starting_time, duration, total)])

    def _write_metadata(self, *, final: bool) -> None:
        text = yaml.safe_dump(self._metadata(final=final), sort_keys=False,
                              default_flow_style=False)
        write_text_atomically(self.metadata_path, text)


@dataclasses.dataclass(frozen=True)
class StorageFileInfo:
    """One storage file of a bag as metadata.yaml lists it.

    Attributes:
        path: file name relative to the bag directory, e.g. 'bag_0.mcap'.
        starting_time_ns: log time of its earliest message [ns]; 0 without messages.
        duration_ns: latest minus earliest log time [ns]; 0 without messages.
        message_count: messages in the file.
    """

    path: str
    starting_time_ns: int
    duration_ns: int
    message_count: int


def build_metadata(*, topics: Sequence[TopicRecord], counts: Mapping[str, int],
                   files: Sequence[StorageFileInfo], custom_data: Mapping[str, str] | None = None,
                   ros_distro: str = ROS_DISTRO) -> dict:
    """Build rosbag2's metadata.yaml content (version 9, the key order rosbag2 writes).

    The bag's starting time, duration and message count follow from its files: the earliest
    start of a file with messages, the latest end, the sum of the counts.

    Args:
        topics: the recorded topics, in the order they are listed.
        counts: messages per topic name (a topic not in it has 0).
        files: the storage files, in bag order.
        custom_data: rosbag2's free-form string map ({} by default).
        ros_distro: the distribution that recorded the bag.

    Returns:
        {'rosbag2_bagfile_information': {...}}
    """
    with_messages = [item for item in files if item.message_count]
    if with_messages:
        start = min(item.starting_time_ns for item in with_messages)
        end = max(item.starting_time_ns + item.duration_ns for item in with_messages)
    else:
        start = end = 0
    topics_with_message_count = [{
        'topic_metadata': {
            'name': topic.name,
            'type': topic.type_name,
            'serialization_format': 'cdr',
            'offered_qos_profiles': [qos.to_rosbag2() for qos in topic.offered_qos_profiles],
            'type_description_hash': topic.type_hash,
        },
        'message_count': int(counts.get(topic.name, 0)),
    } for topic in topics]
    return {'rosbag2_bagfile_information': {
        'version': METADATA_VERSION,
        'storage_identifier': STORAGE_IDENTIFIER,
        'duration': {'nanoseconds': int(end - start)},
        'starting_time': {'nanoseconds_since_epoch': int(start)},
        'message_count': int(sum(item.message_count for item in files)),
        'topics_with_message_count': topics_with_message_count,
        'compression_format': '',
        'compression_mode': '',
        'relative_file_paths': [item.path for item in files],
        'files': [{
            'path': item.path,
            'starting_time': {'nanoseconds_since_epoch': int(item.starting_time_ns)},
            'duration': {'nanoseconds': int(item.duration_ns)},
            'message_count': int(item.message_count),
        } for item in files],
        'custom_data': dict(custom_data or {}),
        'ros_distro': ros_distro,
    }}


def rosbag2_metadata_record(metadata: Mapping) -> tuple[str, dict[str, str]]:
    """The MCAP metadata record rosbag2 writes at the end of a file: (name, key-value map).

    Args:
        metadata: the content of metadata.yaml ({'rosbag2_bagfile_information': {...}}).
    """
    return 'rosbag2', {'serialized_metadata': yaml.safe_dump(
        dict(metadata['rosbag2_bagfile_information']), sort_keys=False,
        default_flow_style=False)}


def read_metadata(bag_dir) -> dict:
    """Load a bag's metadata.yaml.

    Returns:
        The 'rosbag2_bagfile_information' map.

    Raises:
        BagWriterError: the file is missing or is not rosbag2 metadata.
    """
    path = Path(bag_dir) / 'metadata.yaml'
    try:
        content = yaml.safe_load(path.read_text(encoding='utf-8'))
    except (OSError, UnicodeDecodeError, yaml.YAMLError) as error:
        raise BagWriterError(f'cannot read {path}: {error}') from None
    info = content.get('rosbag2_bagfile_information') if isinstance(content, dict) else None
    if not isinstance(info, dict):
        raise BagWriterError(f'{path} has no rosbag2_bagfile_information map')
    return info


def wall_time_ns() -> int:
    """Current wall-clock time [ns since the Unix epoch]."""
    return time.time_ns()
