"""What the node logic and the command line share without Zenoh: the default endpoint and the
Zenoh options of every command, logging, flow-control options, and counted drops of bad input.
Importing this never loads Zenoh, so offline commands (info, diff, eval, smooth, ...) start fast."""

import argparse
import json
import logging
import os
import sys

from schemas import SchemaError, decode
from schemas.errors import ZslamError
from schemas.keys import validate_namespace

log = logging.getLogger("zslam")

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"


PARENT_ENV = "ZSLAM_PARENT_PID"  # set by a command that starts nodes: they end when it does


def watch_parent(stop) -> None:
    """If this process was started by a zslam command (``ZSLAM_PARENT_PID``), call ``stop()``
    when that command dies, however it dies (SIGKILL included): Linux delivers SIGTERM on the
    parent's death (PR_SET_PDEATHSIG), which the node's handler turns into an orderly stop; a
    parent already gone by now stops the node at once. Elsewhere, nothing."""
    parent = os.environ.get(PARENT_ENV)
    if not parent or not sys.platform.startswith("linux"):
        return
    import ctypes
    import signal

    libc = ctypes.CDLL(None, use_errno=True)
    if libc.prctl(1, signal.SIGTERM, 0, 0, 0) != 0:  # PR_SET_PDEATHSIG
        log.warning("cannot watch the parent process (prctl: errno %d)", ctypes.get_errno())
        return
    if os.getppid() != int(parent):
        stop()


def setup_logging(name: str, verbose: bool = False) -> None:
    """Log to stderr with the process's name; ``verbose`` turns on debug for zslam's own loggers
    only (Zenoh, matplotlib and the rest stay at warnings)."""
    logging.basicConfig(
        level=logging.WARNING,
        format=f"%(asctime)s {name} %(levelname)s %(message)s",
        datefmt="%H:%M:%S",
        stream=sys.stderr,
        force=True,
    )
    logging.getLogger("zslam").setLevel(logging.DEBUG if verbose else logging.INFO)


def namespace_argument(text: str) -> str:
    """The argparse type of ``--ns``: a namespace the keys accept (no wildcards, no empty chunks)."""
    try:
        return validate_namespace(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def endpoint_argument(text: str) -> str:
    """The argparse type of ``--connect`` and ``--listen``: an endpoint Zenoh can parse (its own
    rule; Zenoh is loaded only when such an option is given)."""
    import zenoh

    try:
        zenoh.Config().insert_json5("connect/endpoints", json.dumps([text]))
    except Exception:  # zenoh raises its own ZError, with a path into its Rust sources
        raise argparse.ArgumentTypeError(
            f"invalid Zenoh endpoint {text!r}: expected <protocol>/<address>, e.g. {DEFAULT_ENDPOINT}") from None
    return text


def add_zenoh_arguments(parser) -> None:
    parser.add_argument("--ns", default="zslam", type=namespace_argument, help="key namespace (default: zslam)")
    parser.add_argument("--connect", action="append", default=[], metavar="ENDPOINT", type=endpoint_argument,
                        help=f"Zenoh endpoint to connect to (repeatable; default {DEFAULT_ENDPOINT}, where "
                             f"`zslam launch` listens)")
    parser.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", type=endpoint_argument,
                        help="Zenoh endpoint to listen on (peer mode)")
    parser.add_argument("--zenoh-config", metavar="FILE", help="a full Zenoh JSON5 config to start from")
    parser.add_argument("--express", action="store_true",
                        help="send every message at once, unbatched (lower latency at low rates)")


def parse_flow(specs) -> dict[str, list[str]]:
    """``["estimator=odom,scan", "recorder=odom"]`` -> ``{"estimator": ["odom", "scan"], ...}``."""
    out: dict[str, list[str]] = {}
    for spec in specs:
        node, sep, keys = spec.partition("=")
        if not sep or not node or not keys:
            raise ZslamError(f"--flow wants NODE=KEY[,KEY...], got {spec!r}")
        out.setdefault(node, []).extend(k for k in keys.split(",") if k)
    return out


class DropCounter:
    """Counts dropped inputs by cause and logs each cause once (with key and reason)."""

    def __init__(self, logger: logging.Logger = log):
        self.counts: dict[str, int] = {}
        self.logger = logger

    def drop(self, key: str, cause: str, reason: str = "") -> None:
        label = f"{key}: {cause}"
        n = self.counts.get(label, 0)
        if n == 0:
            self.logger.warning("dropped input on %s (%s)%s; further drops of this cause are counted",
                                key, cause, f": {reason}" if reason else "")
        self.counts[label] = n + 1

    @property
    def total(self) -> int:
        return sum(self.counts.values())


def decode_or_drop(kind, key: str, data: bytes, drops: DropCounter):
    """Decode a message or count and log the drop; returns None when dropped."""
    try:
        return decode(kind, data)
    except SchemaError as exc:
        reason = str(exc)
        cause = "malformed JSON" if "malformed" in reason or "truncated" in reason else "invalid message"
        drops.drop(key, cause, reason)
        return None
