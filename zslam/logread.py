"""Reading MCAP logs back, even when the writer was killed or the file is damaged (the indexed
reader refuses such files): records are read forward up to a cut, and chunk by chunk, so a chunk
that fails its checksum or does not decompress costs its own messages only."""

import contextlib
import json
import pathlib
import struct
from dataclasses import dataclass, field

from mcap.exceptions import EndOfFile, InvalidMagic, McapError
from mcap.reader import SeekingReader
from mcap.records import Attachment, Channel, Chunk, Message, Metadata, Schema
from mcap.stream_reader import StreamReader, breakup_chunk

from nodes.reorder import CompletionTracker, format_runs
from schemas import EndOfStream, Keys, SchemaError, decode
from schemas.errors import LogError
from schemas.scenario import Scenario, parse_scenario, with_estimator


@dataclass
class LogContents:
    """What was read from a log: messages in file order (those asked for), channels, metadata,
    attachments, and whether the file was complete."""

    messages: list[tuple[str, int, int, bytes]] = field(default_factory=list)  # (topic, log_time, seq, data)
    channels: dict[str, str] = field(default_factory=dict)  # topic -> schema name
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    complete: bool = True
    error: str = ""
    damaged_chunks: list[str] = field(default_factory=list)  # one description per chunk skipped
    _by_topic: dict | None = field(default=None, repr=False, compare=False)

    @property
    def damage(self) -> str:
        """What is wrong with the file, as a phrase ("" if complete): cut short, damaged, or both."""
        if self.complete:
            return ""
        cut = self.error.split("; ")[-1] if self.damaged_chunks else self.error
        parts = [f"damaged ({len(self.damaged_chunks)} chunk(s) unreadable, their messages lost: "
                 f"{'; '.join(self.damaged_chunks[:3])})"] if self.damaged_chunks else []
        if cut and not (self.damaged_chunks and cut == self.error):
            parts.append(f"cut short ({cut})")
        return " and ".join(parts)

    def topic(self, topic: str) -> list[tuple[int, int, bytes]]:
        """The (log_time, seq, data) of one topic's messages, in file order (indexed once)."""
        if self._by_topic is None:
            self._by_topic = {}
            for k, t, s, d in self.messages:
                self._by_topic.setdefault(k, []).append((t, s, d))
        return self._by_topic.get(topic, [])


class LogReader:
    """One forward pass over a log, without holding it: :meth:`messages` yields (topic,
    log_time, seq, data) as the records come, and fills ``contents`` (channels, metadata,
    attachments; ``complete`` and ``error`` once the pass is over) but not its message list.
    A file cut short yields what was flushed before the cut; a damaged chunk is skipped, named in
    ``contents.damaged_chunks``, and the pass goes on with the next one."""

    def __init__(self, path: str | pathlib.Path):
        self.path = pathlib.Path(path)
        if not self.path.exists():
            raise LogError(f"no such log: {self.path}")
        self.contents = LogContents()

    def messages(self, topics=None, progress=None):
        """The messages, all of them or those whose topic is in ``topics``."""
        out, path = self.contents, self.path
        try:
            f = open(path, "rb")
        except OSError as exc:
            raise LogError(f"cannot open {path}: {exc.strerror}") from None
        count = unnamed = 0
        with f:
            names, schemas, channel_schema = _summary_channels(f)  # known up front if the summary is intact
            for cid, topic in names.items():
                out.channels[topic] = schemas.get(channel_schema[cid], "")
            saw_footer = False
            try:
                for record in self._records(f):
                    if isinstance(record, Message):
                        count += 1
                        topic = names.get(record.channel_id)
                        if topic is None:  # its channel was defined in a chunk that was lost
                            unnamed += 1
                            continue
                        if topics is None or topic in topics:
                            yield topic, record.log_time, record.sequence, record.data
                        if progress and count % 10000 == 0:
                            progress(count)
                    elif isinstance(record, Channel):
                        names[record.id] = record.topic
                        out.channels[record.topic] = schemas.get(record.schema_id, "")
                    elif isinstance(record, Schema):
                        schemas[record.id] = record.name
                    elif isinstance(record, Metadata):
                        out.metadata[record.name] = dict(record.metadata)
                    elif isinstance(record, Attachment):
                        out.attachments[record.name] = record.data
                    elif type(record).__name__ == "Footer":
                        saw_footer = True
            except (McapError, EOFError, ValueError, KeyError, OSError, struct.error) as exc:
                if not count and not out.channels:
                    size = path.stat().st_size
                    if size == 0:
                        reason = "the file is empty"
                    elif isinstance(exc, InvalidMagic):
                        reason = "it does not begin with MCAP's magic bytes"
                    elif isinstance(exc, (EndOfFile, EOFError, struct.error)):
                        reason = f"it ends after {size} bytes, before any whole record of its channels or messages"
                    else:
                        reason = str(exc) or type(exc).__name__
                    raise LogError(f"{path} is not a readable MCAP file: {reason}") from None
                out.complete = False
                out.error = str(exc) or type(exc).__name__
            else:
                if not saw_footer:
                    out.complete = False
                    out.error = "no footer"
            if unnamed:
                out.damaged_chunks.append(f"{unnamed} messages whose channel was defined in a lost chunk")
            if out.damaged_chunks:
                out.complete = False
                lost = f"{len(out.damaged_chunks)} damaged chunk(s) skipped: {'; '.join(out.damaged_chunks[:3])}"
                out.error = f"{lost}; {out.error}" if out.error else lost

    def _records(self, f):
        """The file's records in order, chunks broken up one at a time; a chunk that fails its
        checksum or its decompression is recorded in ``damaged_chunks`` and skipped."""
        for record in StreamReader(f, emit_chunks=True, record_size_limit=1 << 30).records:
            if not isinstance(record, Chunk):
                yield record
                continue
            try:
                inner = breakup_chunk(record, validate_crc=True)
            except Exception as exc:  # CRC, zstd or record-framing errors inside this chunk only
                self.contents.damaged_chunks.append(
                    f"{len(record.data)} bytes of messages logged {record.message_start_time / 1e9:.3f}-"
                    f"{record.message_end_time / 1e9:.3f} s ({type(exc).__name__}: {str(exc)[:80]})")
                continue
            yield from inner


def _summary_channels(f) -> tuple[dict[int, str], dict[int, str], dict[int, int]]:
    """Channel topics, schema names and each channel's schema id, by id, from the file's summary
    section if it can be read (so a lost chunk does not take the definitions of the channels it
    held); else empty."""
    try:
        summary = SeekingReader(f, validate_crcs=False).get_summary()
    except Exception:  # cut short or damaged: the forward pass will find what it can
        summary = None
    finally:
        f.seek(0)
    if summary is None:
        return {}, {}, {}
    return ({cid: c.topic for cid, c in summary.channels.items()},
            {sid: sc.name for sid, sc in summary.schemas.items()},
            {cid: c.schema_id for cid, c in summary.channels.items()})


def read_log(path: str | pathlib.Path, progress=None, topics=None) -> LogContents:
    """Read a log forward record by record, keeping the messages (of ``topics``, if given)."""
    reader = LogReader(path)
    reader.contents.messages = list(reader.messages(topics, progress))
    return reader.contents


def scenario_of(contents: LogContents) -> tuple[Scenario, str]:
    """The scenario a log was made with (its metadata, else its attached .toml) and its text;
    the defaults and "" when it carries none."""
    text = contents.metadata.get("zslam", {}).get("scenario_toml")
    if text is None:
        text = next((d.decode() for n, d in contents.attachments.items() if n.endswith(".toml")), None)
    if not text:
        return Scenario(), ""
    scenario = parse_scenario(text, "scenario stored in the log")
    return with_estimator(scenario, estimator_overrides_of(contents)), text


def estimator_overrides_of(contents: LogContents) -> dict:
    """The estimator settings the log's command line changed over its scenario text."""
    stored = contents.metadata.get("zslam", {}).get("estimator_overrides")
    if not stored:
        return {}
    try:
        overrides = json.loads(stored)
    except ValueError:
        raise LogError("the log's estimator_overrides metadata is not JSON") from None
    if not isinstance(overrides, dict):
        raise LogError("the log's estimator_overrides metadata is not a JSON object")
    return overrides


class LogCheck:
    """Whether a log, or the messages a command records, is complete, gathered message by message
    (launch reads its log back through it, replay its estimator's answers): every expected end
    marker (``node:stream``) in, every announced stream gap-free up to its end marker's last seq,
    and the estimator's final account of its inputs, with no seq missing and no stall."""

    def __init__(self, keys: Keys, expected_eos):
        self.keys = keys
        self.expected_eos = expected_eos
        self.tracker = CompletionTracker()
        self.pairs: set[str] = set()
        self.diag = None
        self._eos_prefix = keys.ns + "/eos/"

    def add(self, topic: str, seq: int, data: bytes) -> None:
        """One message (``seq``: the MCAP sequence, which the recorder sets to the message's seq)."""
        if topic.startswith(self._eos_prefix):
            with contextlib.suppress(SchemaError):
                eos = decode(EndOfStream, data)
                self.pairs.add(f"{topic[len(self._eos_prefix):]}:{eos.stream}")
                self.tracker.ended(f"{self.keys.ns}/{eos.stream}", eos.last_seq)
        elif topic == self.keys.diag("estimator"):
            with contextlib.suppress(ValueError):
                d = json.loads(data)
                if d.get("final") or self.diag is None or not self.diag.get("final"):
                    self.diag = d
        else:
            self.tracker.seen(topic, seq)

    def complete(self) -> bool:
        """Everything expected is in (the estimator's own account may still name problems)."""
        return (set(self.expected_eos) <= self.pairs and self.tracker.complete()
                and self.diag is not None and bool(self.diag.get("final")))

    def problems(self) -> list[str]:
        problems = []
        missing_eos = sorted(set(self.expected_eos) - self.pairs)
        if missing_eos:
            problems.append(f"no end-of-stream marker for {', '.join(missing_eos)}")
        for key in sorted(self.tracker.last_seq):
            runs = self.tracker.missing_runs(key)
            if runs:
                problems.append(f"{self.keys.suffix(key)}: seq(s) missing from the log: {format_runs(runs)}")
        if self.diag is None or not self.diag.get("final"):
            problems.append("no final diagnostics from the estimator: its input accounting is unknown")
        else:
            problems += self.diag.get("problems", [])
        return problems
