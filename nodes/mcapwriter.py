"""Writing MCAP logs in the layout of DESIGN.md section 6 (the recorder's and every command's)."""

import json
import logging
import pathlib

import msgspec
from mcap.exceptions import EndOfFile
from mcap.records import Channel, Message
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

from schemas import Header, Keys, json_schema

log = logging.getLogger("zslam.mcap")

_header_decoder = msgspec.json.Decoder(Header)
DIAG_SCHEMA = {"type": "object", "description": "node-defined diagnostics (not deterministic)"}


class McapRecorder:
    """Writes messages as received, one channel per key, log/publish time = stamp, sequence = seq."""

    def __init__(self, path: str | pathlib.Path, keys: Keys, metadata: dict[str, str] | None = None,
                 attachments: list[tuple[str, str, bytes]] = (), foxglove=None):
        """``foxglove``: a :class:`nodes.foxglove.FoxgloveChannels` whose derived messages are
        written beside the originals (channels in Foxglove's well-known schemas)."""
        self.path = pathlib.Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.keys = keys
        self._file = open(self.path, "wb")
        self._writer = Writer(self._file, compression=CompressionType.ZSTD, chunk_size=256 * 1024)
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
        log_time = min(max(stamp_ns, 0), 2**64 - 1)
        self._writer.add_message(channel_id=self._channel(key), log_time=log_time, publish_time=log_time,
                                 sequence=min(max(seq, 0), 2**32 - 1), data=data)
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
