"""Make an unfinished rosbag2 MCAP bag complete again (``crosshead bag recover BAG``).

What ``ros2 bag reindex`` is for rosbag2, for MCAP bags; plain Python, no rclpy.

A recorder killed hard (SIGKILL, the OOM killer, a power cut) leaves its MCAP file without
summary and footer, ending inside the chunk it was filling, beside a provisional
metadata.yaml. Readers that start from the summary refuse such a file (rosbags: "File end
magic is invalid"), but everything before the cut is intact:

- :class:`RecordScan` reads a file's records from the start, each one only when all its
  bytes are in the file and parse, a chunk only when its size and CRC check out, and stops
  at the first record that does not.
- :func:`recover_bag` rewrites each unfinished file from those records (schemas; channels
  with their metadata, so the offered QoS and type hash the recorder stored; messages with
  their log and publish times and sequence numbers; other metadata records; attachments),
  chunked and zstd compressed, with summary and footer, and writes a metadata.yaml that
  matches (topics, types, offered QoS, counts per topic, start, duration, files).
  In place, nothing is ever half-written: the new files go to a staging folder inside the
  bag, are synced to disk and then renamed over the old ones, the storage files first and
  metadata.yaml last. An interruption between the renames leaves complete storage files
  and a stale metadata.yaml, which the next call rewrites.
- :func:`inspect_bag` tells whether a bag needs it (``crosshead report`` and
  ``crosshead play`` ask before they read).

A bag is complete when every storage file ends with its footer and a readable summary and
metadata.yaml lists those files and agrees with them on topics, types, offered QoS and
message counts. :func:`recover_bag` leaves a complete bag untouched, byte for byte.
"""

from __future__ import annotations

import dataclasses
import io
import os
import shutil
import struct
import sys
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path

import yaml

from crosshead_bringup.bag_writer import (
    ROS_DISTRO,
    BagWriterError,
    StorageFileInfo,
    TopicRecord,
    build_metadata,
    parse_offered_qos_profiles,
    read_metadata,
    rosbag2_metadata_record,
    write_text_atomically,
)

#: The eight bytes an MCAP file starts and ends with.
MCAP_MAGIC = b'\x89MCAP0\r\n'
#: Folder inside the bag where an in-place recovery writes its files before the swap.
STAGING_DIR = '.recovering'
#: Uncompressed chunk size of rewritten files [bytes] (the recorder's default).
CHUNK_SIZE = 1 << 20
#: A chunk that claims more uncompressed bytes than this is treated as damage [bytes].
MAX_CHUNK_BYTES = 1 << 31

_RECORD_PREFIX = struct.Struct('<BQ')  # opcode, record length


class BagRecoveryError(BagWriterError):
    """The path is not a bag, or its files cannot be read or rewritten."""


# ----------------------------------------------------------------------- reading a file

class _ExactBytes(io.BytesIO):
    """A record's bytes that refuse to be read past their end (a short read is damage)."""

    def read(self, size=-1):
        data = super().read(size)
        if size is not None and size >= 0 and len(data) < size:
            from mcap.exceptions import EndOfFile
            raise EndOfFile(f'record ends {size - len(data)} byte(s) early')
        return data


def _parse_record(opcode: int, body: bytes) -> list:
    """The records of interest in one record's bytes (a chunk gives its content)."""
    from mcap.data_stream import ReadDataStream
    from mcap.opcode import Opcode
    from mcap.records import Attachment, Channel, Chunk, Header, Message, Metadata, Schema

    stream = ReadDataStream(_ExactBytes(body))
    if opcode == Opcode.HEADER:
        return [Header.read(stream)]
    if opcode == Opcode.SCHEMA:
        return [Schema.read(stream)]
    if opcode == Opcode.CHANNEL:
        return [Channel.read(stream)]
    if opcode == Opcode.MESSAGE:
        return [Message.read(stream, len(body))]
    if opcode == Opcode.METADATA:
        return [Metadata.read(stream)]
    if opcode == Opcode.ATTACHMENT:
        return [Attachment.read(stream)]
    if opcode == Opcode.CHUNK:
        return _chunk_records(Chunk.read(stream))
    return []  # indexes, statistics, summary offsets: a writer rebuilds them


def _chunk_data(chunk) -> bytes:
    """A chunk's uncompressed records, checked against its size and CRC."""
    import zlib

    from mcap.exceptions import McapError

    if chunk.uncompressed_size > MAX_CHUNK_BYTES:
        raise McapError(f'chunk claims {chunk.uncompressed_size} uncompressed bytes')
    if chunk.compression == 'zstd':
        import zstandard
        declared = zstandard.frame_content_size(chunk.data)
        if declared not in (-1, chunk.uncompressed_size):
            raise McapError(f'zstd frame holds {declared} bytes, the chunk says '
                            f'{chunk.uncompressed_size}')
        data = zstandard.decompress(chunk.data, max_output_size=chunk.uncompressed_size)
    elif chunk.compression == 'lz4':
        import lz4.frame
        data = lz4.frame.decompress(chunk.data)
    elif chunk.compression == '':
        data = bytes(chunk.data)
    else:
        raise McapError(f'unknown chunk compression {chunk.compression!r}')
    if len(data) != chunk.uncompressed_size:
        raise McapError(f'chunk holds {len(data)} bytes, its header says '
                        f'{chunk.uncompressed_size}')
    if chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc:
        raise McapError('chunk CRC does not match its content')
    return data


def _chunk_records(chunk) -> list:
    from mcap.exceptions import McapError
    from mcap.opcode import Opcode

    data = _chunk_data(chunk)
    records, offset = [], 0
    while offset < len(data):
        if len(data) - offset < _RECORD_PREFIX.size:
            raise McapError('chunk ends inside a record')
        opcode, length = _RECORD_PREFIX.unpack_from(data, offset)
        start = offset + _RECORD_PREFIX.size
        if length > len(data) - start:
            raise McapError('a record runs past the end of its chunk')
        if opcode in (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE):
            records.extend(_parse_record(opcode, data[start:start + length]))
        offset = start + length
    return records


class RecordScan:
    """The intact records at the start of one MCAP file; iterate it once.

    Yields the Header, Schema, Channel, Message, Metadata and Attachment records (mcap
    library types) in file order, a chunk's records in place of the chunk. A record is
    yielded only when all its bytes are in the file and parse; a chunk's records only when
    its decompressed size and CRC match its header. The scan ends at the end of the data
    section (DataEnd or Footer record) or before the first record that fails those checks.
    Memory stays within one record (one chunk).

    Attributes, set while iterating:
        path: the file.
        intact_bytes: length of the intact part [bytes], from the start of the file.
        file_size: the file's size [bytes].
        data_complete: the scan reached the end of the data section.
        stop_reason: why it stopped before that ('' when data_complete).
        chunks: chunks whose records were yielded.
    """

    def __init__(self, path):
        self.path = Path(path)
        self.intact_bytes = 0
        self.file_size = 0
        self.data_complete = False
        self.stop_reason = ''
        self.chunks = 0

    @property
    def dropped_bytes(self) -> int:
        """Bytes after the intact part."""
        return self.file_size - self.intact_bytes

    def __iter__(self) -> Iterator:
        from mcap.opcode import Opcode

        with open(self.path, 'rb') as handle:
            self.file_size = os.fstat(handle.fileno()).st_size
            if handle.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                self.stop_reason = 'not an MCAP file (no MCAP magic at the start)'
                return
            offset = self.intact_bytes = len(MCAP_MAGIC)
            while True:
                prefix = handle.read(_RECORD_PREFIX.size)
                if len(prefix) < _RECORD_PREFIX.size:
                    self.stop_reason = (f'the file ends at byte {offset + len(prefix)} without '
                                        'footer')
                    return
                opcode, length = _RECORD_PREFIX.unpack(prefix)
                left = self.file_size - offset - _RECORD_PREFIX.size
                if length > left:
                    self.stop_reason = (f'{_opcode_name(opcode)} record at byte {offset} is cut '
                                        f'off: {length} byte(s) announced, {left} in the file')
                    return
                body = handle.read(length)
                try:
                    records = _parse_record(opcode, body)
                except Exception as error:  # noqa: BLE001 - any parse failure marks damage
                    self.stop_reason = (f'{_opcode_name(opcode)} record at byte {offset} is '
                                        f'damaged: {error}')
                    return
                offset += _RECORD_PREFIX.size + length
                self.intact_bytes = offset
                if opcode == Opcode.CHUNK:
                    self.chunks += 1
                yield from records
                if opcode in (Opcode.DATA_END, Opcode.FOOTER):
                    self.data_complete = True
                    return


def _opcode_name(opcode: int) -> str:
    from mcap.opcode import Opcode

    try:
        return Opcode(opcode).name.lower()
    except ValueError:
        return f'unknown (opcode {opcode})'


@dataclasses.dataclass
class _FileContent:
    """What one storage file holds: channels in file order, their schemas, counts, times."""

    name: str
    schemas: dict = dataclasses.field(default_factory=dict)
    channels: dict = dataclasses.field(default_factory=dict)
    counts: dict[int, int] = dataclasses.field(default_factory=dict)
    message_count: int = 0
    start_ns: int = 0
    end_ns: int = 0

    def add_message(self, channel_id: int, log_time_ns: int) -> None:
        self.counts[channel_id] = self.counts.get(channel_id, 0) + 1
        if self.message_count == 0:
            self.start_ns = self.end_ns = log_time_ns
        else:
            self.start_ns = min(self.start_ns, log_time_ns)
            self.end_ns = max(self.end_ns, log_time_ns)
        self.message_count += 1

    def topics(self) -> list[TopicRecord]:
        """The file's topics as metadata.yaml describes them (first channel of a name)."""
        found: dict[str, TopicRecord] = {}
        for channel_id, channel in self.channels.items():
            if channel.topic in found:
                continue
            schema = self.schemas.get(channel.schema_id)
            metadata = dict(channel.metadata)
            try:
                offered = tuple(parse_offered_qos_profiles(
                    metadata.get('offered_qos_profiles', '')))
            except BagWriterError:
                offered = ()
            found[channel.topic] = TopicRecord(
                name=channel.topic, type_name=schema.name if schema is not None else '',
                offered_qos_profiles=offered, type_hash=metadata.get('topic_type_hash', ''),
                channel_id=channel_id)
        return list(found.values())

    def topic_counts(self) -> dict[str, int]:
        counts: dict[str, int] = {}
        for channel_id, channel in self.channels.items():
            counts[channel.topic] = counts.get(channel.topic, 0) + self.counts.get(channel_id, 0)
        return counts

    def storage_info(self) -> StorageFileInfo:
        duration = self.end_ns - self.start_ns if self.message_count else 0
        return StorageFileInfo(self.name, self.start_ns if self.message_count else 0,
                               duration, self.message_count)


def _content_of_intact_file(path: Path) -> _FileContent | None:
    """A file's content from its footer and summary; None when it has no intact ones."""
    from mcap.reader import SeekingReader
    from mcap.records import Channel, Message, Schema

    try:
        size = path.stat().st_size
        with open(path, 'rb') as handle:
            if handle.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                return None
            handle.seek(-len(MCAP_MAGIC), os.SEEK_END)
            if handle.read(len(MCAP_MAGIC)) != MCAP_MAGIC:
                return None
            handle.seek(0)
            summary = SeekingReader(handle, record_size_limit=size).get_summary()
    except Exception:  # noqa: BLE001 - an unreadable footer or summary: not intact
        return None
    content = _FileContent(path.name)
    if summary is not None and summary.statistics is not None:
        content.schemas = dict(summary.schemas)
        content.channels = dict(sorted(summary.channels.items()))
        statistics = summary.statistics
        content.counts = {int(k): int(v) for k, v in statistics.channel_message_counts.items()}
        content.message_count = int(statistics.message_count)
        content.start_ns = int(statistics.message_start_time)
        content.end_ns = int(statistics.message_end_time)
        return content
    # A valid file without summary statistics: count by reading it.
    scan = RecordScan(path)
    for record in scan:
        if isinstance(record, Schema):
            content.schemas.setdefault(record.id, record)
        elif isinstance(record, Channel):
            content.channels.setdefault(record.id, record)
        elif isinstance(record, Message):
            content.add_message(record.channel_id, record.log_time)
    return content if scan.data_complete else None


# ------------------------------------------------------------------------- the bag

@dataclasses.dataclass(frozen=True)
class BagLocation:
    """Where a bag's files are.

    Attributes:
        bag_dir: the bag directory.
        files: its MCAP storage files, in bag order.
        metadata: metadata.yaml's 'rosbag2_bagfile_information', None when it is missing or
            unreadable.
    """

    bag_dir: Path
    files: tuple[Path, ...]
    metadata: dict | None


def locate_bag(bag) -> BagLocation:
    """Find a bag's directory, storage files and metadata.

    Args:
        bag: the bag directory or one of its .mcap files. A directory without a readable
            metadata.yaml is a bag when it holds .mcap files (they are its files, sorted).

    Raises:
        BagRecoveryError: the path does not exist or is not an MCAP bag (no .mcap file,
            another storage, compressed files, listed files missing).
    """
    path = Path(bag)
    if path.is_file():
        if path.suffix != '.mcap':
            raise BagRecoveryError(f'{path} is not a bag: neither a bag directory nor an .mcap '
                                   'file')
        bag_dir = path.parent
    elif path.is_dir():
        bag_dir = path
    else:
        raise BagRecoveryError(f'{path} does not exist')
    metadata = None
    if (bag_dir / 'metadata.yaml').exists():
        try:
            metadata = read_metadata(bag_dir)
        except BagWriterError:
            metadata = None  # rewritten from the files
    files: list[Path] = []
    if metadata is not None:
        storage = metadata.get('storage_identifier')
        if storage != 'mcap':
            raise BagRecoveryError(f'{bag_dir} uses storage {storage!r}; only MCAP bags can be '
                                   'read or recovered here')
        if str(metadata.get('compression_mode') or '').lower() not in ('', 'none'):
            raise BagRecoveryError(f"{bag_dir} has compression_mode "
                                   f"{metadata.get('compression_mode')!r}; compressed storage "
                                   'files are not supported')
        names = metadata.get('relative_file_paths')
        if isinstance(names, list) and names and all(isinstance(n, str) for n in names):
            files = [bag_dir / Path(name).name for name in names]
            missing = [str(item) for item in files if not item.is_file()]
            if missing:
                raise BagRecoveryError(f'{bag_dir}: storage file(s) listed in metadata.yaml are '
                                       f'missing: {missing}')
    if not files:
        files = sorted(item for item in bag_dir.glob('*.mcap') if item.is_file())
        if not files:
            raise BagRecoveryError(f'{path} is not a bag: no readable metadata.yaml and no .mcap '
                                   'file')
    if path.is_file() and path.resolve() not in {item.resolve() for item in files}:
        raise BagRecoveryError(f'{path} is not one of the files of the bag in {bag_dir} '
                               f'({", ".join(item.name for item in files)})')
    return BagLocation(bag_dir, tuple(files), metadata)


def _metadata_problem(metadata: Mapping | None, files: Sequence[Path],
                      contents: Sequence[_FileContent]) -> str:
    """'' when metadata.yaml describes the files as they are, else what disagrees."""
    if metadata is None:
        return 'metadata.yaml is missing or unreadable'
    try:
        listed = [Path(name).name for name in metadata.get('relative_file_paths') or []]
        if listed != [item.name for item in files]:
            return f'metadata.yaml lists files {listed}'
        total = sum(content.message_count for content in contents)
        if int(metadata['message_count']) != total:
            return (f"metadata.yaml says {metadata['message_count']} message(s), the files hold "
                    f'{total}')
        described = {}
        for item in metadata['topics_with_message_count'] or []:
            topic = item['topic_metadata']
            described[topic['name']] = (
                topic['type'],
                tuple(parse_offered_qos_profiles(topic.get('offered_qos_profiles') or [])),
                int(item['message_count']))
    except (KeyError, TypeError, ValueError, BagWriterError) as error:
        return f'metadata.yaml is malformed: {error!r}'
    counts: dict[str, int] = {}
    actual: dict[str, tuple] = {}
    for content in contents:
        for name, count in content.topic_counts().items():
            counts[name] = counts.get(name, 0) + count
        for topic in content.topics():
            actual.setdefault(topic.name, (topic.type_name, topic.offered_qos_profiles))
    actual = {name: (*value, counts.get(name, 0)) for name, value in actual.items()}
    if described != actual:
        differing = sorted(name for name in set(described) | set(actual)
                           if described.get(name) != actual.get(name))
        return f'metadata.yaml disagrees with the files on {", ".join(differing)}'
    return ''


@dataclasses.dataclass(frozen=True)
class BagInspection:
    """Whether a bag is complete, and if not, what is wrong.

    Attributes:
        location: the bag's directory, files and metadata.
        unfinished_files: storage files without an intact footer and summary.
        metadata_problem: why metadata.yaml does not describe the files ('' when it does;
            checked only when every file is intact).
        files_in_use: unfinished files that a running writer still holds (its lock).
    """

    location: BagLocation
    unfinished_files: tuple[Path, ...]
    metadata_problem: str
    files_in_use: tuple[Path, ...] = ()

    @property
    def complete(self) -> bool:
        """Every file intact and metadata.yaml matching them."""
        return not self.unfinished_files and not self.metadata_problem

    def describe(self) -> str:
        """What is wrong, in a few words ('complete' when nothing is)."""
        if self.files_in_use:
            names = ', '.join(item.name for item in self.files_in_use)
            return f'unfinished: {names} is still being written by a running recorder'
        if self.unfinished_files:
            names = ', '.join(item.name for item in self.unfinished_files)
            return f'unfinished: {names} has no footer and summary (its recorder did not close it)'
        if self.metadata_problem:
            return f'stale metadata: {self.metadata_problem}'
        return 'complete'


def _inspect(location: BagLocation) -> tuple[BagInspection, dict[Path, _FileContent | None]]:
    contents: dict[Path, _FileContent | None] = {}
    for path in location.files:
        try:
            with open(path, 'rb') as handle:
                start = handle.read(len(MCAP_MAGIC))
        except OSError as error:
            raise BagRecoveryError(f'cannot read {path}: {error.strerror or error}') from None
        if start != MCAP_MAGIC:
            raise BagRecoveryError(f'{path} is not an MCAP file (no MCAP magic at its start)')
        contents[path] = _content_of_intact_file(path)
    unfinished = tuple(path for path, content in contents.items() if content is None)
    problem = '' if unfinished else _metadata_problem(
        location.metadata, location.files, [contents[path] for path in location.files])
    in_use = tuple(path for path in unfinished if _locked(path))
    return BagInspection(location, unfinished, problem, in_use), contents


def _locked(path: Path) -> bool:
    """True while a writer holds the file's lock (bag_writer.BagWriter takes it)."""
    import fcntl

    with open(path, 'rb') as handle:
        try:
            fcntl.flock(handle.fileno(), fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            return True
        fcntl.flock(handle.fileno(), fcntl.LOCK_UN)
    return False


def inspect_bag(bag) -> BagInspection:
    """Tell whether a bag is complete, without changing anything.

    Args:
        bag: the bag directory or one of its .mcap files.

    Raises:
        BagRecoveryError: not an MCAP bag, or a file that is not MCAP at all.
    """
    return _inspect(locate_bag(bag))[0]


# ----------------------------------------------------------------------- recovering

@dataclasses.dataclass(frozen=True)
class BagRecovery:
    """What :func:`recover_bag` did.

    Attributes:
        bag_dir: the bag that was asked for.
        output_dir: where the recovered bag is: bag_dir in place, or the copy.
        was_complete: the bag needed nothing (in place: no file was touched).
        message_count: messages in the recovered bag.
        topic_counts: messages per topic in the recovered bag.
        rewritten_files: names of the storage files rewritten from their intact records.
        dropped_bytes: bytes of unfinished or damaged tails left out, over all files.
        chunks: complete chunks read from the rewritten files.
        metadata_rewritten: metadata.yaml was written anew.
        reasons: per rewritten file, where and why its intact part ends.
    """

    bag_dir: Path
    output_dir: Path
    was_complete: bool
    message_count: int
    topic_counts: dict[str, int]
    rewritten_files: tuple[str, ...] = ()
    dropped_bytes: int = 0
    chunks: int = 0
    metadata_rewritten: bool = False
    reasons: tuple[str, ...] = ()

    def summary(self) -> str:
        """One line: what was kept and what was done."""
        topics = f'{self.message_count} message(s) on {len(self.topic_counts)} topic(s)'
        copied = self.output_dir != self.bag_dir
        if self.was_complete:
            done = f'copied to {self.output_dir}' if copied else 'nothing changed'
            return f'{self.bag_dir} is complete ({topics}); {done}'
        where = f' into {self.output_dir}' if copied else ''
        text = f'recovered {self.bag_dir}{where}: kept {topics}'
        if self.rewritten_files:
            text += (f' from {self.chunks} complete chunk(s) of '
                     f'{", ".join(self.rewritten_files)}')
            if self.dropped_bytes:
                text += f', left out {self.dropped_bytes} byte(s) of an unfinished tail'
        if self.metadata_rewritten:
            text += '; metadata.yaml written'
        return text


def _bag_metadata(contents: Sequence[_FileContent], original: Mapping | None) -> dict:
    topics: dict[str, TopicRecord] = {}
    counts: dict[str, int] = {}
    for content in contents:
        for topic in content.topics():
            topics.setdefault(topic.name, topic)
        for name, count in content.topic_counts().items():
            counts[name] = counts.get(name, 0) + count
    original = original or {}
    custom = original.get('custom_data')
    if not (isinstance(custom, dict) and all(isinstance(k, str) and isinstance(v, str)
                                             for k, v in custom.items())):
        custom = {}
    distro = original.get('ros_distro')
    return build_metadata(topics=list(topics.values()), counts=counts,
                          files=[content.storage_info() for content in contents],
                          custom_data=custom,
                          ros_distro=distro if isinstance(distro, str) else ROS_DISTRO)


def _rewrite(source: Path, target: Path, *, chunk_size: int,
             original: Mapping | None) -> tuple[_FileContent, RecordScan]:
    """Write the intact records of ``source`` as a complete MCAP file ``target`` (synced)."""
    from mcap.records import Attachment, Channel, Header, Message, Metadata, Schema
    from mcap.writer import CompressionType, Writer

    scan = RecordScan(source)
    content = _FileContent(source.name)
    schema_ids: dict[int, int] = {}
    channel_ids: dict[int, int] = {}
    with open(target, 'wb') as handle:
        writer = Writer(handle, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        started = False
        for record in scan:
            if isinstance(record, Header):
                if not started:
                    writer.start(profile=record.profile, library=record.library)
                    started = True
                continue
            if not started:
                break  # MCAP puts the header first; without it nothing else is trusted
            if isinstance(record, Schema):
                if record.id not in schema_ids:
                    schema_ids[record.id] = writer.register_schema(
                        name=record.name, encoding=record.encoding, data=record.data)
                    content.schemas[schema_ids[record.id]] = record
            elif isinstance(record, Channel):
                if record.id in channel_ids or (record.schema_id and
                                                record.schema_id not in schema_ids):
                    continue
                new_id = writer.register_channel(
                    topic=record.topic, message_encoding=record.message_encoding,
                    schema_id=schema_ids.get(record.schema_id, 0), metadata=dict(record.metadata))
                channel_ids[record.id] = new_id
                content.channels[new_id] = dataclasses.replace(
                    record, id=new_id, schema_id=schema_ids.get(record.schema_id, 0))
            elif isinstance(record, Message):
                new_id = channel_ids.get(record.channel_id)
                if new_id is None:
                    continue
                writer.add_message(channel_id=new_id, log_time=record.log_time,
                                   data=record.data, publish_time=record.publish_time,
                                   sequence=record.sequence)
                content.add_message(new_id, record.log_time)
            elif isinstance(record, Metadata):
                if record.name != 'rosbag2':  # written anew below, describing what is kept
                    writer.add_metadata(record.name, dict(record.metadata))
            elif isinstance(record, Attachment):
                writer.add_attachment(create_time=record.create_time, log_time=record.log_time,
                                      name=record.name, media_type=record.media_type,
                                      data=record.data)
        if not started:
            raise BagRecoveryError(f'{source} has no readable MCAP header '
                                   f'({scan.stop_reason or "no records"})')
        writer.add_metadata(*rosbag2_metadata_record(_bag_metadata([content], original)))
        writer.finish()
        handle.flush()
        os.fsync(handle.fileno())
    return content, scan


def _fsync_directory(path: Path) -> None:
    descriptor = os.open(path, os.O_RDONLY)
    try:
        os.fsync(descriptor)
    finally:
        os.close(descriptor)


def _write_yaml(path: Path, content: dict) -> None:
    write_text_atomically(path, yaml.safe_dump(content, sort_keys=False,
                                               default_flow_style=False))


def recover_bag(bag, *, output=None, chunk_size: int = CHUNK_SIZE) -> BagRecovery:
    """Make an unfinished rosbag2 MCAP bag complete: summary, footer, matching metadata.yaml.

    Every storage file without an intact footer and summary is rewritten from its intact
    records (every message of every complete chunk, with its times, sequence number and
    channel metadata); metadata.yaml is written from what the files then hold. A complete
    bag is left as it is.

    Args:
        bag: the bag directory or one of its .mcap files.
        output: None to recover in place (files are replaced only by complete, synced
            files, by rename); or a directory, which must not exist or be empty, to write
            a recovered copy there and leave the bag untouched (a complete bag is copied).
        chunk_size: uncompressed chunk size of rewritten files [bytes], >= 1.

    Returns:
        A :class:`BagRecovery`: counts kept (total and per topic), whether the bag was
        complete, where the result is and what was rewritten.

    Raises:
        BagRecoveryError: the path is not an MCAP bag, a file is not MCAP or unreadable, or
            the output cannot be written.
    """
    if int(chunk_size) < 1:
        raise BagRecoveryError(f'chunk_size must be >= 1 byte, got {chunk_size!r}')
    location = locate_bag(bag)
    try:
        if output is None:
            return _recover_in_place(location, int(chunk_size))
        return _recover_copy(location, Path(output), int(chunk_size))
    except OSError as error:
        raise BagRecoveryError(f'cannot recover {location.bag_dir}: {error}') from None


def _recover_in_place(location: BagLocation, chunk_size: int) -> BagRecovery:
    bag_dir = location.bag_dir
    inspection, contents = _inspect(location)
    if inspection.complete:
        return _result(location, bag_dir, contents, was_complete=True)
    if inspection.files_in_use:
        raise BagRecoveryError(f'{bag_dir} is still being recorded '
                               f'({", ".join(p.name for p in inspection.files_in_use)} is open '
                               'in a running writer); stop the recorder first')
    staging = bag_dir / STAGING_DIR
    # A staging folder left by an interrupted recovery holds only copies: the bag's own
    # files are replaced by rename, never written.
    shutil.rmtree(staging, ignore_errors=True)
    staging.mkdir()
    scans = []
    try:
        for path in inspection.unfinished_files:
            contents[path], scan = _rewrite(path, staging / path.name, chunk_size=chunk_size,
                                            original=location.metadata)
            scans.append(scan)
        ordered = [contents[path] for path in location.files]
        _write_yaml(staging / 'metadata.yaml', _bag_metadata(ordered, location.metadata))
    except BaseException:
        shutil.rmtree(staging, ignore_errors=True)  # nothing of the bag was touched yet
        raise
    for path in inspection.unfinished_files:
        os.replace(staging / path.name, path)
    _fsync_directory(bag_dir)
    os.replace(staging / 'metadata.yaml', bag_dir / 'metadata.yaml')
    _fsync_directory(bag_dir)
    shutil.rmtree(staging, ignore_errors=True)
    leftover = bag_dir / 'metadata.yaml.tmp'  # the recorder's, when it died while writing it
    if leftover.is_file():
        leftover.unlink()
    return _result(location, bag_dir, contents, scans=scans, metadata_rewritten=True)


def _recover_copy(location: BagLocation, output: Path, chunk_size: int) -> BagRecovery:
    if output.exists() and (not output.is_dir() or any(output.iterdir())):
        raise BagRecoveryError(f'recovery output {output} exists and is not an empty directory')
    inspection, contents = _inspect(location)
    output.mkdir(parents=True, exist_ok=True)
    scans = []
    for path in location.files:
        if contents[path] is None:
            contents[path], scan = _rewrite(path, output / path.name, chunk_size=chunk_size,
                                            original=location.metadata)
            scans.append(scan)
        else:
            shutil.copyfile(path, output / path.name)
    if inspection.complete:
        shutil.copyfile(location.bag_dir / 'metadata.yaml', output / 'metadata.yaml')
    else:
        _write_yaml(output / 'metadata.yaml',
                    _bag_metadata([contents[path] for path in location.files],
                                  location.metadata))
    return _result(location, output, contents, scans=scans, was_complete=inspection.complete,
                   metadata_rewritten=not inspection.complete)


def _result(location: BagLocation, output_dir: Path, contents: Mapping[Path, _FileContent],
            *, scans: Sequence[RecordScan] = (), was_complete: bool = False,
            metadata_rewritten: bool = False) -> BagRecovery:
    counts: dict[str, int] = {}
    for path in location.files:
        for name, count in contents[path].topic_counts().items():
            counts[name] = counts.get(name, 0) + count
    return BagRecovery(
        bag_dir=location.bag_dir, output_dir=output_dir, was_complete=was_complete,
        message_count=sum(contents[path].message_count for path in location.files),
        topic_counts=counts, rewritten_files=tuple(scan.path.name for scan in scans),
        dropped_bytes=sum(scan.dropped_bytes for scan in scans),
        chunks=sum(scan.chunks for scan in scans), metadata_rewritten=metadata_rewritten,
        reasons=tuple(f'{scan.path.name}: {scan.stop_reason or "data section complete"}'
                      for scan in scans))


# ---------------------------------------------------------------------------- CLI

def add_bag_arguments(parser) -> None:
    """Add the ``crosshead bag`` verbs to an argparse parser."""
    verbs = parser.add_subparsers(dest='bag_command', required=True)
    recover = verbs.add_parser(
        'recover', help='make an unfinished bag (its recorder was killed) readable again',
        description='Rewrite the unfinished MCAP file(s) of a bag from their complete chunks, '
                    'with summary, footer and a matching metadata.yaml, in place and safely '
                    '(new files are synced, then renamed over the old ones). A complete bag is '
                    'left unchanged.')
    recover.add_argument('bag', help='bag directory or its .mcap file')


def bag_command(args) -> int:
    """Run ``crosshead bag VERB``; returns the exit code (0 done, 1 failed)."""
    if args.bag_command == 'recover':
        try:
            result = recover_bag(args.bag)
        except BagRecoveryError as error:
            print(f'crosshead bag recover: {error}', file=sys.stderr)
            return 1
        print(f'crosshead bag recover: {result.summary()}')
        width = max((len(name) for name in result.topic_counts), default=0)
        for name, count in sorted(result.topic_counts.items()):
            print(f'  {name:<{width}}  {count}')
        return 0
    return 2
