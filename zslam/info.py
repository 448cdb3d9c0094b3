"""``zslam info LOG``: what a log holds, including whether it was cut short."""

import json

from zslam.logread import LogReader


def summarize(path) -> dict:
    """Counts and time spans per channel, metadata and attachments, in one streaming pass."""
    reader = LogReader(path)
    channels = {}
    total, start, end = 0, None, None
    for topic, stamp, _seq, _ in reader.messages():
        ch = channels.get(topic)
        if ch is None:
            ch = channels[topic] = {"schema": "", "count": 0, "first_ns": stamp, "last_ns": stamp}
        ch["count"] += 1
        ch["first_ns"] = min(ch["first_ns"], stamp)
        ch["last_ns"] = max(ch["last_ns"], stamp)
        total += 1
        start = stamp if start is None else min(start, stamp)
        end = stamp if end is None else max(end, stamp)
    c = reader.contents
    for topic, schema in c.channels.items():
        channels.setdefault(topic, {"schema": schema, "count": 0, "first_ns": None, "last_ns": None})["schema"] = schema
    meta = {k: {kk: vv for kk, vv in v.items() if kk != "scenario_toml"} for k, v in c.metadata.items()}
    return {
        "path": str(path),
        "complete": c.complete,
        "cut_short": None if c.complete else c.error,
        "damage": c.damage,
        "messages": total,
        "start_ns": start,
        "end_ns": end,
        "channels": dict(sorted(channels.items())),
        "metadata": meta,
        "attachments": sorted(c.attachments),
    }


def add_arguments(parser) -> None:
    parser.add_argument("log")
    parser.add_argument("--json", action="store_true", help="machine-readable output")


def run(args) -> int:
    s = summarize(args.log)
    if args.json:
        print(json.dumps(s, indent=2))
        return 0
    print(f"log:      {s['path']}")
    if not s["complete"]:
        print(f"WARNING:  file was {s['damage']}; showing every message that could be read")
    span = (s["end_ns"] - s["start_ns"]) / 1e9 if s["messages"] else 0.0
    print(f"messages: {s['messages']}   time span: {span:.3f} s")
    print("channels:")
    for topic, ch in s["channels"].items():
        print(f"  {topic:<34} {ch['schema']:<18} {ch['count']:>8}")
    for name, meta in s["metadata"].items():
        print(f"metadata {name}:")
        for k, v in meta.items():
            print(f"  {k}: {v}")
    if s["attachments"]:
        print(f"attachments: {', '.join(s['attachments'])}")
    return 0
