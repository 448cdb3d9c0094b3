"""``zslam echo KEY`` and ``zslam get [KEY]``: messages from the live bus, and answers of its
queryables (``estimate/state``), one JSON line each. KEY is relative to --ns unless it already
starts with it."""

import asyncio
import json
import signal

from nodes.runtime import Inbox, open_session, zenoh_config
from nodes.support import DEFAULT_ENDPOINT
from schemas import Keys, SchemaError, decode
from schemas.errors import ZslamError


def in_namespace(key: str, ns: str) -> str:
    """``key`` under namespace ``ns`` (as given if it already starts with it)."""
    return key if key == ns or key.startswith(ns + "/") else f"{ns}/{key.lstrip('/')}"


async def get(args) -> int:
    """Query KEY (default estimate/state) once and print every reply as a JSON line."""
    conf = zenoh_config("client", args.connect or [DEFAULT_ENDPOINT], (), args.zenoh_config)
    session = await asyncio.to_thread(open_session, conf)
    key = in_namespace(args.key, args.ns)
    try:
        replies = await asyncio.to_thread(lambda: list(session.get(key, timeout=args.timeout)))
    finally:
        session.close()
    answered = 0
    for reply in replies:
        if reply.ok is None:
            print(json.dumps({"key": key, "error": reply.err.payload.to_bytes().decode("utf-8", "replace")}))
            continue
        data = reply.ok.payload.to_bytes()
        try:
            print(json.dumps({"key": str(reply.ok.key_expr), "message": json.loads(data)}, separators=(",", ":")))
        except ValueError:
            print(json.dumps({"key": str(reply.ok.key_expr), "payload": data.decode("utf-8", "replace")}))
        answered += 1
    if not answered:
        raise ZslamError(f"no answer from {key} within {args.timeout:g} s: is an estimator running in namespace "
                         f"{args.ns!r}?")
    return 0


async def echo(args) -> int:
    connect = args.connect or [DEFAULT_ENDPOINT]
    conf = zenoh_config("client", connect, (), args.zenoh_config)
    session = await asyncio.to_thread(open_session, conf)
    key = in_namespace(args.key, args.ns)
    keys = Keys(args.ns)
    loop = asyncio.get_running_loop()
    inbox = Inbox(loop)
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, inbox.close)
    sub = inbox.subscribe(session, key)
    seen = 0
    try:
        while args.count is None or seen < args.count:
            item = await inbox.next()
            if item is None:
                break
            key, data = item
            kind = keys.message_type(key) if keys else None
            if kind is not None:
                try:
                    line = json.dumps({"key": key, "message": json.loads(data)}, separators=(",", ":"))
                    decode(kind, data)
                except (SchemaError, ValueError) as exc:
                    line = json.dumps({"key": key, "error": str(exc), "payload": data.decode("utf-8", "replace")})
            else:
                try:
                    line = json.dumps({"key": key, "message": json.loads(data)}, separators=(",", ":"))
                except ValueError:
                    line = json.dumps({"key": key, "payload": data.decode("utf-8", "replace")})
            print(line, flush=True)
            seen += 1
    finally:
        sub.undeclare()
        session.close()
    return 0
