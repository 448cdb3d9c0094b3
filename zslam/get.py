"""``zslam get [KEY]``: query a queryable of the live bus once (by default the estimator's full
state, ``estimate/state``) and print every reply as a JSON line."""

import asyncio
import json

from nodes.support import DEFAULT_ENDPOINT, add_zenoh_arguments
from schemas.errors import ZslamError
from zslam import common
from zslam.echo import in_namespace


async def get(args) -> int:
    """Query KEY (default estimate/state) once and print every reply as a JSON line."""
    from nodes.runtime import open_session, zenoh_config

    common.check_seconds("timeout", args.timeout)
    key = in_namespace(args.key, args.ns)
    conf = zenoh_config("client", args.connect or [DEFAULT_ENDPOINT], (), args.zenoh_config)
    session = await asyncio.to_thread(open_session, conf)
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


def add_arguments(parser) -> None:
    parser.description = ("Prints each reply as a JSON line. estimate/state holds the full mean, covariance "
                          "(row-major) and landmark ids at the estimator's latest stamp.")
    parser.add_argument("key", nargs="?", default="estimate/state", help="key under --ns (default: estimate/state)")
    parser.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for replies (default 10)")
    add_zenoh_arguments(parser)


def run(args) -> int:
    return asyncio.run(get(args))
