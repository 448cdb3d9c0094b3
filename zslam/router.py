"""``zslam router``: a standalone Zenoh router for nodes on several hosts (what ``zslam launch``
embeds), until Ctrl-C or SIGTERM. Nodes elsewhere join it with ``zslam node NAME --connect EP``
and a launch with ``zslam launch --connect EP``."""

import signal
import threading

from nodes.runtime import open_session, zenoh_config
from nodes.support import DEFAULT_ENDPOINT, endpoint_argument, log
from zslam import common


def add_arguments(parser) -> None:
    parser.description = ("Runs a Zenoh router listening on --listen (default " + DEFAULT_ENDPOINT + "; give "
                          "e.g. tcp/0.0.0.0:7447 to serve other hosts) until Ctrl-C. Scouting stays off; "
                          "--zenoh-config starts from a full Zenoh JSON5 config (authentication, TLS).")
    parser.add_argument("--listen", action="append", default=[], metavar="ENDPOINT", type=endpoint_argument,
                        help=f"endpoint to listen on (repeatable; default {DEFAULT_ENDPOINT})")
    parser.add_argument("--zenoh-config", metavar="FILE", help="a full Zenoh JSON5 config to start from")


def run(args) -> int:
    listen = args.listen or [DEFAULT_ENDPOINT]
    own = common.zenoh_config_of(args.zenoh_config, "router") if args.zenoh_config else None
    session = open_session(zenoh_config("router", (), listen, own))
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    try:
        print(f"router {session.zid()} listening on {', '.join(listen)} (Ctrl-C to stop)", flush=True)
        while not stop.wait(0.5):
            pass
        log.info("router stopping")
    finally:
        session.close()
    return 0
