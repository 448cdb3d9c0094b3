"""Reading MCAP logs back, even when the writer was killed (the indexed reader refuses such
files; the stream reader reads forward up to the cut)."""

import contextlib
import json
import pathlib
from dataclasses import dataclass, field

from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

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
    _by_topic: dict | None = field(default=None, repr=False, compare=False)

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
    A file cut short yields what was flushed before the cut."""

    def __init__(self, path: str | pathlib.Path):
        self.path = pathlib.Path(path)
        if not self.path.exists():
            raise LogError(f"no such log: {self.path}")
        self.contents = LogContents()

    def messages(self, topics=None, progress=None):
        """The messages, all of them or those whose topic is in ``topics``."""
        out, path = self.contents, self.path
        schemas: dict[int, str] = {}
        names: dict[int, str] = {}
        try:
            f = open(path, "rb")
        except OSError as exc:
            raise LogError(f"cannot open {path}: {exc.strerror}") from None
        count = 0
        with f:
            saw_footer = False
            try:
                for record in StreamReader(f, validate_crcs=True).records:
                    if isinstance(record, Message):
                        count += 1
                        topic = names[record.channel_id]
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
            except (McapError, EOFError, ValueError, KeyError, OSError) as exc:
                if not count and not out.channels:
                    reason = "the file is empty" if path.stat().st_size == 0 else (str(exc) or type(exc).__name__)
                    raise LogError(f"{path} is not a readable MCAP file: {reason}") from None
                out.complete = False
                out.error = str(exc) or type(exc).__name__
            else:
                if not saw_footer:
                    out.complete = False
                    out.error = "no footer"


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
