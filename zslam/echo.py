"""``zslam echo KEY``: messages from the live bus, one JSON line each. KEY is relative to --ns
unless it already starts with it."""

import asyncio
import json
import re
import signal

from nodes.support import DEFAULT_ENDPOINT, add_zenoh_arguments
from schemas import Keys, SchemaError, decode
from schemas.errors import ZslamError


def in_namespace(key: str, ns: str) -> str:
    """``key`` under namespace ``ns`` (as given if it already starts with it), checked by Zenoh's
    rules for key expressions (a one-line error, before any session is opened)."""
    import zenoh

    full = key if key == ns or key.startswith(ns + "/") else f"{ns}/{key.lstrip('/')}"
    try:
        zenoh.KeyExpr(full)
    except Exception as exc:  # zenoh raises its own ZError, with a path into its Rust sources
        reason = re.sub(r"\s+at /\S+$", "", str(exc)).split("`: ", 1)[-1]
        raise ZslamError(f"invalid key expression {full!r}: {reason}") from None
    return full


async def echo(args) -> int:
    from nodes.runtime import Inbox, open_session, zenoh_config

    if args.count is not None and args.count < 1:
        raise ZslamError(f"--count must be >= 1, got {args.count}")
    key = in_namespace(args.key, args.ns)
    connect = args.connect or [DEFAULT_ENDPOINT]
    conf = zenoh_config("client", connect, (), args.zenoh_config)
    session = await asyncio.to_thread(open_session, conf)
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


def add_arguments(parser) -> None:
    parser.add_argument("key", help="key expression under --ns, e.g. estimate/pose or '**' (a key already starting "
                                    "with the namespace is taken as is)")
    parser.add_argument("--count", type=int, help="stop after this many messages")
    add_zenoh_arguments(parser)


def run(args) -> int:
    return asyncio.run(echo(args))
