"""Writing MCAP logs in the layout of DESIGN.md section 6 (the recorder's and every command's)."""

import json
import logging
import pathlib
import struct
import zlib

import msgspec
import zstandard
from mcap.data_stream import RecordBuilder
from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Message,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.records import Header as McapHeader
from mcap.stream_reader import StreamReader
from mcap.writer import MCAP0_MAGIC

from schemas import Header, Keys, json_schema
from schemas.errors import ZslamError

log = logging.getLogger("zslam.mcap")

_header_decoder = msgspec.json.Decoder(Header)
DIAG_SCHEMA = {"type": "object", "description": "node-defined diagnostics (not deterministic)"}


_MESSAGE_HEAD = struct.Struct("<BQHIQQ")  # opcode, record length, channel, sequence, log and publish time


class ChunkedWriter:
    """An MCAP writer with the layout of ``mcap.writer.Writer`` as the recorder uses it (zstd
    chunks, message indexes, repeated schemas and channels, statistics, summary offsets, CRCs of
    chunks and summary): the same bytes for the same calls, with a message path that packs each
    record in one step. mcap's writer builds every message as a dataclass and writes it field by
    field, about 10 us a message here, a tenth of a replay's time; the rare records (schemas,
    channels, chunks, the summary) still go through mcap's own record classes."""

    def __init__(self, stream, chunk_size: int = 1024 * 1024):
        self._stream = stream
        self._chunk_size = chunk_size
        self._chunk = bytearray()  # the records of the chunk in progress, uncompressed
        self._chunk_messages = 0
        self._chunk_start = self._chunk_end = 0
        self._chunk_index: dict[int, list[int]] = {}  # channel -> [log_time, offset, log_time, ...]
        self._schemas: dict[int, Schema] = {}
        self._channels: dict[int, Channel] = {}
        self._chunk_indexes: list[ChunkIndex] = []
        self._attachment_indexes: list[AttachmentIndex] = []
        self._metadata_indexes: list[MetadataIndex] = []
        self._message_counts: dict[int, int] = {}  # per channel, in the order of their first message

    @staticmethod
    def _record(record) -> bytes:
        builder = RecordBuilder()
        record.write(builder)
        return builder.end()

    def start(self, profile: str = "", library: str = "") -> None:
        self._stream.write(MCAP0_MAGIC)
        self._stream.write(self._record(McapHeader(profile, library)))

    def register_schema(self, name: str, encoding: str, data: bytes) -> int:
        sid = len(self._schemas) + 1
        self._schemas[sid] = schema = Schema(id=sid, data=data, encoding=encoding, name=name)
        self._add_to_chunk(self._record(schema))
        return sid

    def register_channel(self, topic: str, message_encoding: str, schema_id: int) -> int:
        cid = len(self._channels) + 1
        self._channels[cid] = channel = Channel(id=cid, topic=topic, message_encoding=message_encoding,
                                                schema_id=schema_id, metadata={})
        self._add_to_chunk(self._record(channel))
        return cid

    def add_message(self, channel_id: int, log_time: int, data: bytes, publish_time: int, sequence: int) -> None:
        self._message_counts[channel_id] = self._message_counts.get(channel_id, 0) + 1
        if self._chunk_messages == 0:
            self._chunk_start = self._chunk_end = log_time
        elif log_time < self._chunk_start:
            self._chunk_start = log_time
        elif log_time > self._chunk_end:
            self._chunk_end = log_time
        self._chunk_messages += 1
        chunk = self._chunk
        index = self._chunk_index.get(channel_id)
        if index is None:
            index = self._chunk_index[channel_id] = []
        index += (log_time, len(chunk))
        chunk += _MESSAGE_HEAD.pack(Opcode.MESSAGE, 22 + len(data), channel_id, sequence, log_time, publish_time)
        self._add_to_chunk(data)

    def _add_to_chunk(self, data: bytes) -> None:
        """Append to the chunk in progress; past the chunk size it is finished."""
        self._chunk += data
        if len(self._chunk) > self._chunk_size:
            self._finish_chunk()

    def add_attachment(self, create_time: int, log_time: int, name: str, media_type: str, data: bytes) -> None:
        offset = self._stream.tell()
        record = self._record(Attachment(create_time=create_time, log_time=log_time, name=name,
                                         media_type=media_type, data=data))
        self._stream.write(record)
        self._attachment_indexes.append(AttachmentIndex(offset=offset, length=len(record), create_time=create_time,
                                                        log_time=log_time, data_size=len(data), name=name,
                                                        media_type=media_type))

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        offset = self._stream.tell()
        record = self._record(Metadata(name=name, metadata=data))
        self._stream.write(record)
        self._metadata_indexes.append(MetadataIndex(offset=offset, length=len(record), name=name))

    def _finish_chunk(self) -> None:
        """The chunk in progress, if it holds a message, out with its message indexes."""
        if self._chunk_messages == 0:
            return
        raw = bytes(self._chunk)
        compressed = zstandard.compress(raw)
        chunk_start = self._stream.tell()
        record = self._record(Chunk(compression="zstd", data=compressed, message_start_time=self._chunk_start,
                                    message_end_time=self._chunk_end, uncompressed_crc=zlib.crc32(raw),
                                    uncompressed_size=len(raw)))
        self._stream.write(record)
        index_start = chunk_start + len(record)
        offsets, parts, length = {}, [], 0
        for cid, flat in self._chunk_index.items():
            offsets[cid] = index_start + length
            part = struct.pack(f"<BQHI{len(flat)}Q", Opcode.MESSAGE_INDEX, 6 + 8 * len(flat), cid, 8 * len(flat),
                               *flat)
            parts.append(part)
            length += len(part)
        self._stream.write(b"".join(parts))
        self._chunk_indexes.append(ChunkIndex(
            message_start_time=self._chunk_start, message_end_time=self._chunk_end, chunk_start_offset=chunk_start,
            chunk_length=len(record), message_index_offsets=offsets, message_index_length=length,
            compression="zstd", compressed_size=len(compressed), uncompressed_size=len(raw)))
        self._chunk = bytearray()
        self._chunk_messages = 0
        self._chunk_index = {}

    def flush(self) -> None:
        """Finish the chunk in progress (if it holds a message) and flush the stream."""
        self._finish_chunk()
        self._stream.flush()

    def finish(self) -> None:
        """The last chunk, the data end, the summary and the footer; the stream stays open."""
        self._finish_chunk()
        self._stream.write(self._record(DataEnd(0)))
        summary_start = self._stream.tell()
        summary, offsets = bytearray(), []
        chunks = self._chunk_indexes  # every message is in one: the file's times are theirs
        stats = Statistics(attachment_count=len(self._attachment_indexes), channel_count=len(self._channels),
                           channel_message_counts=self._message_counts, chunk_count=len(chunks),
                           message_count=sum(self._message_counts.values()),
                           metadata_count=len(self._metadata_indexes),
                           message_start_time=min((c.message_start_time for c in chunks), default=0),
                           message_end_time=max((c.message_end_time for c in chunks), default=0),
                           schema_count=len(self._schemas))
        for opcode, records in ((Opcode.SCHEMA, self._schemas.values()), (Opcode.CHANNEL, self._channels.values()),
                                (Opcode.STATISTICS, [stats]), (Opcode.CHUNK_INDEX, self._chunk_indexes),
                                (Opcode.ATTACHMENT_INDEX, self._attachment_indexes),
                                (Opcode.METADATA_INDEX, self._metadata_indexes)):
            start = len(summary)
            for record in records:
                summary += self._record(record)
            offsets.append(SummaryOffset(group_opcode=opcode, group_start=summary_start + start,
                                         group_length=len(summary) - start))
        offset_start = summary_start + len(summary)
        for offset in offsets:
            summary += self._record(offset)
        crc = zlib.crc32(struct.pack("<BQQQ", Opcode.FOOTER, 20, summary_start, offset_start), zlib.crc32(summary))
        self._stream.write(summary)
        self._stream.write(self._record(Footer(summary_start=summary_start, summary_offset_start=offset_start,
                                               summary_crc=crc)))
        self._stream.write(MCAP0_MAGIC)


def open_for_writing(path: pathlib.Path, mode: str = "wb"):
    """``path`` opened for writing (its directory made if missing), or a one-line error."""
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        return open(path, mode)
    except (FileExistsError, NotADirectoryError):  # a file where a directory of the path should be
        blocker = next(p for p in path.parents if p.exists())
        raise ZslamError(f"cannot write {path}: {blocker} is not a directory") from None
    except OSError as exc:
        raise ZslamError(f"cannot write {path}: {exc.strerror or exc}") from None


def check_writable(path: pathlib.Path) -> None:
    """The one-line error of :func:`open_for_writing` now, before the work whose output it is
    (a file that did not exist is not left behind; one that did is not changed)."""
    existed = path.exists()
    open_for_writing(path, "ab").close()
    if not existed:
        path.unlink()


class McapRecorder:
    """Writes messages as received, one channel per key, log/publish time = stamp, sequence = seq."""

    def __init__(self, path: str | pathlib.Path, keys: Keys, metadata: dict[str, str] | None = None,
                 attachments: list[tuple[str, str, bytes]] = (), foxglove=None):
        """``foxglove``: a :class:`nodes.foxglove.FoxgloveChannels` whose derived messages are
        written beside the originals (channels in Foxglove's well-known schemas)."""
        self.path = pathlib.Path(path)
        self.keys = keys
        self._file = open_for_writing(self.path)
        self._writer = ChunkedWriter(self._file, chunk_size=256 * 1024)
        self._writer.start(profile="", library="zslam")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self.counts: dict[str, int] = {}
        self.dropped = 0
        self._pending = 0
        self.foxglove = foxglove
        for name, media, data in attachments:
            self._writer.add_attachment(create_time=0, log_time=0, name=name, media_type=media, data=data)
        if metadata:
            self._writer.add_metadata("zslam", metadata)

    def _channel(self, key: str) -> int:
        ch = self._channels.get(key)
        if ch is None:
            kind = self.keys.message_type(key)
            name = kind.__name__ if kind else "zslam.Diagnostics"
            sid = self._schemas.get(name)
            if sid is None:
                schema = json_schema(kind) if kind else DIAG_SCHEMA
                sid = self._schemas[name] = self._writer.register_schema(
                    name=name, encoding="jsonschema", data=json.dumps(schema).encode())
            ch = self._channels[key] = self._writer.register_channel(
                topic=key, message_encoding="json", schema_id=sid)
        return ch

    def write(self, key: str, data: bytes, stamp_ns: int | None = None, seq: int | None = None) -> int | None:
        """Record one payload and return its seq; payloads without a valid stamp/seq header are
        counted and dropped (None)."""
        if stamp_ns is None or seq is None:
            try:
                h = _header_decoder.decode(data)
                stamp_ns, seq = h.stamp_ns, h.seq
            except (msgspec.ValidationError, msgspec.DecodeError):
                if key.startswith(self.keys.ns + "/diag/"):
                    stamp_ns, seq = 0, 0
                else:
                    self.dropped += 1
                    return None
        # the payload keeps the true values; MCAP's index fields (u64 time, u32 sequence) get them
        # clamped into range, so an absurd stamp or seq is still recorded, never silently dropped
        log_time = stamp_ns if 0 <= stamp_ns < 2**64 else min(max(stamp_ns, 0), 2**64 - 1)
        sequence = seq if 0 <= seq < 2**32 else min(max(seq, 0), 2**32 - 1)
        self._writer.add_message(self._channel(key), log_time, data, log_time, sequence)
        self.counts[key] = self.counts.get(key, 0) + 1
        self._pending += 1
        if self.foxglove is not None:
            for topic, schema, stamp, payload, schema_data in self.foxglove.on_message(key, data):
                self.write_with_schema(topic, schema, schema_data, stamp, self.foxglove.seq, payload)
        return seq

    def write_with_schema(self, topic: str, schema_name: str, schema: bytes, stamp_ns: int, seq: int,
                          data: bytes) -> None:
        """Record a message on a channel whose JSON Schema is given (e.g. a Foxglove schema)."""
        ch = self._channels.get(topic)
        if ch is None:
            sid = self._schemas.get(schema_name)
            if sid is None:
                sid = self._schemas[schema_name] = self._writer.register_schema(
                    name=schema_name, encoding="jsonschema", data=schema)
            ch = self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding="json", schema_id=sid)
        self._writer.add_message(channel_id=ch, log_time=stamp_ns, publish_time=stamp_ns, sequence=seq, data=data)
        self.counts[topic] = self.counts.get(topic, 0) + 1
        self._pending += 1

    def flush(self) -> None:
        """Finish the chunk in progress so a crash loses nothing written so far."""
        if self._pending:
            self._writer.flush()
            self._pending = 0
        self._file.flush()  # to the OS: a reader of the file (a resuming estimator's inputs) sees it

    def finish(self, extra_metadata: dict[str, str] | None = None) -> None:
        self.flush()
        if extra_metadata:
            self._writer.add_metadata("zslam.recorder", extra_metadata)
        self._writer.finish()
        self._file.close()


def read_back(path: str | pathlib.Path):
    """(topic, sequence, data) of every message in a file a :class:`McapRecorder` is still
    writing, up to its last flush (the recorder reads its own file back; no summary yet)."""
    with open(path, "rb") as f:
        topics: dict[int, str] = {}
        try:
            for record in StreamReader(f).records:
                if isinstance(record, Channel):
                    topics[record.id] = record.topic
                elif isinstance(record, Message):
                    yield topics[record.channel_id], record.sequence, record.data
        except EndOfFile:  # the end of what was flushed
            return
