"""Reading MCAP logs back, even when the writer was killed (the indexed reader refuses such
files; the stream reader reads forward up to the cut)."""

import pathlib
from dataclasses import dataclass, field

from mcap.exceptions import McapError
from mcap.records import Attachment, Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader

from schemas.errors import LogError
from schemas.scenario import Scenario, parse_scenario


@dataclass
class LogContents:
    """Everything read from a log: messages in file order, channels, metadata, attachments."""

    messages: list[tuple[str, int, int, bytes]] = field(default_factory=list)  # (topic, log_time, seq, data)
    channels: dict[str, str] = field(default_factory=dict)  # topic -> schema name
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    complete: bool = True
    error: str = ""

    def topic(self, topic: str) -> list[tuple[int, int, bytes]]:
        return [(t, s, d) for k, t, s, d in self.messages if k == topic]


def read_log(path: str | pathlib.Path, progress=None) -> LogContents:
    """Read a log forward record by record; a file cut short yields what was flushed before the cut."""
    path = pathlib.Path(path)
    if not path.exists():
        raise LogError(f"no such log: {path}")
    out = LogContents()
    schemas: dict[int, str] = {}
    topics: dict[int, str] = {}
    try:
        f = open(path, "rb")
    except OSError as exc:
        raise LogError(f"cannot open {path}: {exc.strerror}") from None
    with f:
        saw_footer = False
        try:
            for record in StreamReader(f, validate_crcs=True).records:
                if isinstance(record, Message):
                    out.messages.append((topics[record.channel_id], record.log_time, record.sequence, record.data))
                    if progress and len(out.messages) % 10000 == 0:
                        progress(len(out.messages))
                elif isinstance(record, Channel):
                    topics[record.id] = record.topic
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
            if not out.messages and not out.channels:
                reason = "the file is empty" if path.stat().st_size == 0 else (str(exc) or type(exc).__name__)
                raise LogError(f"{path} is not a readable MCAP file: {reason}") from None
            out.complete = False
            out.error = str(exc) or type(exc).__name__
        else:
            if not saw_footer:
                out.complete = False
                out.error = "no footer"
    return out


def scenario_of(contents: LogContents) -> tuple[Scenario, str]:
    """The scenario a log was made with (its metadata, else its attached .toml) and its text;
    the defaults and "" when it carries none."""
    text = contents.metadata.get("zslam", {}).get("scenario_toml")
    if text is None:
        text = next((d.decode() for n, d in contents.attachments.items() if n.endswith(".toml")), None)
    if not text:
        return Scenario(), ""
    return parse_scenario(text, "scenario stored in the log"), text
