"""``zslam echo KEY``: decode and print messages from the live bus, one JSON line each."""

import asyncio
import json
import signal

from nodes.runtime import DEFAULT_ENDPOINT, Inbox, open_session, zenoh_config
from schemas import Keys, SchemaError, decode


async def echo(args) -> int:
    connect = args.connect or [DEFAULT_ENDPOINT]
    conf = zenoh_config("client", connect, (), args.zenoh_config)
    session = await asyncio.to_thread(open_session, conf)
    keys = Keys(args.key.split("/", 1)[0]) if "/" in args.key and "*" not in args.key.split("/", 1)[0] else None
    loop = asyncio.get_running_loop()
    inbox = Inbox(loop)
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, inbox.close)
    sub = inbox.subscribe(session, args.key)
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
