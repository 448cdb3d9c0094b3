"""What every zslam process shares: Zenoh configuration and sessions, lossless publishers, the
bridge from Zenoh callback threads to asyncio, liveliness, signals and logging.

zenoh-python has no asyncio API: subscriber callbacks run on Zenoh threads, so they only copy the
payload and hand it to the event loop with ``call_soon_threadsafe``.
"""

import asyncio
import collections
import contextlib
import json
import logging
import pathlib
import re
import signal
import socket
import threading
import time

import msgspec
import zenoh

from nodes.support import DEFAULT_ENDPOINT, watch_parent
from schemas import Ack, encode
from schemas.errors import ZslamError

log = logging.getLogger("zslam")

LINGER_S = 0.5


def free_tcp_endpoint() -> str:
    """A tcp/127.0.0.1:PORT endpoint on a currently free loopback port."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def zenoh_config(mode: str, connect=(), listen=(), config_file: str | None = None,
                 connect_timeout_ms: int = 10_000, low_latency: bool = False) -> zenoh.Config:
    """A Zenoh config: multicast scouting off, explicit endpoints, loopback only by default.

    With ``config_file`` the user's JSON5 config is the start (TLS, auth, ACL...); the mode and
    the given endpoints are added, and the loopback hardening is kept for what the file leaves
    out: multicast scouting stays off unless the file mentions ``multicast``, and a session
    listens only where told unless the file mentions ``listen`` (Zenoh's defaults would scout
    on 224.0.0.224:7446 and listen on every interface).

    ``low_latency`` offers Zenoh's low-latency transport (the sender writes to the socket itself,
    no hop to a transmit thread; no QoS). A link uses it only if both ends offer it, and it
    cannot carry a message over 64 KiB (no fragmentation): only small fixed-size messages may go
    through a session that offers it. A router may offer it: its other links stay normal.
    """
    if config_file:
        try:
            conf = zenoh.Config.from_file(config_file)
            text = pathlib.Path(config_file).read_text(errors="replace")
        except Exception as exc:  # zenoh raises its own ZError
            raise ZslamError(f"cannot load Zenoh config {config_file}: {exc}") from None
        if "multicast" not in text:
            conf.insert_json5("scouting/multicast/enabled", "false")
        if "listen" not in text:
            conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    else:
        conf = zenoh.Config()
        conf.insert_json5("scouting/multicast/enabled", "false")
        conf.insert_json5("scouting/gossip/enabled", "true")
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    conf.insert_json5("mode", json.dumps(mode))
    if low_latency:
        conf.insert_json5("transport/unicast/lowlatency", "true")
        conf.insert_json5("transport/unicast/qos/enabled", "false")
    if connect:
        conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
        conf.insert_json5("connect/timeout_ms", str(connect_timeout_ms))
        conf.insert_json5("connect/retry", '{"period_init_ms": 100, "period_max_ms": 500}')
    if listen and config_file:
        conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
    return conf


def open_session(conf: zenoh.Config) -> zenoh.Session:
    """``zenoh.open``, with its failures as one line that says what to do."""
    try:
        return zenoh.open(conf)
    except Exception as exc:  # zenoh raises its own ZError with a path into its Rust sources
        raise ZslamError(_session_error(conf, str(exc))) from None


def _session_error(conf: zenoh.Config, reason: str) -> str:
    def endpoints(key: str) -> str:
        try:
            return ", ".join(json.loads(conf.get_json(key))) or "(none)"
        except Exception:
            return "(unknown)"

    if "Address already in use" in reason or "os error 98" in reason:
        return (f"cannot listen on {endpoints('listen/endpoints')}: the address is in use (another zslam launch, "
                f"or a Zenoh router?); pick a free one with --listen tcp/127.0.0.1:PORT, or join that one with "
                f"--connect")
    if "Unable to connect" in reason:
        return (f"cannot connect to {endpoints('connect/endpoints')}: nothing answers there; start `zslam launch` "
                f"(or a Zenoh router) first, or point --connect at one")
    return "cannot open Zenoh session: " + re.sub(r"\s+at /\S+", "", reason).strip()


def declare_publisher(session: zenoh.Session, key: str, schema: str | None = None, express: bool = False):
    """A lossless publisher: reliable, congestion control BLOCK, JSON encoding with schema name.

    ``express`` sends each message at once instead of batching (lower latency, lower throughput)."""
    encoding = zenoh.Encoding.APPLICATION_JSON
    if schema:
        encoding = encoding.with_schema(schema)
    return session.declare_publisher(
        key,
        encoding=encoding,
        congestion_control=zenoh.CongestionControl.BLOCK,
        reliability=zenoh.Reliability.RELIABLE,
        express=express,
    )


class Publishers:
    """Lazily declared lossless publishers, one per key; ``put`` encodes a message."""

    def __init__(self, session: zenoh.Session, express: bool = False):
        self.session = session
        self.express = express
        self.published = False
        self._pubs: dict[str, zenoh.Publisher] = {}

    def get(self, key: str, schema: str | None = None):
        pub = self._pubs.get(key)
        if pub is None:
            pub = self._pubs[key] = declare_publisher(self.session, key, schema, self.express)
        return pub

    def declare(self, schemas: dict[str, str | None]) -> list[str]:
        """Declare the publishers of these keys (key -> schema name) now: a publisher declared
        just before its first put can lose that put while routes are made. Returns the keys."""
        for key, schema in schemas.items():
            self.get(key, schema)
        return list(schemas)

    def put(self, key: str, msg) -> bytes:
        data = encode(msg)
        self.put_bytes(key, data, type(msg).__name__)
        return data

    def put_bytes(self, key: str, data: bytes, schema: str | None = None) -> None:
        self.get(key, schema).put(data)
        self.published = True

    async def wait_matching(self, keys, timeout: float = 10.0, required: bool = True) -> bool:
        """Wait until every publisher in ``keys`` has a matching subscriber (routes exist).

        A put before that can be lost. Raises on timeout when ``required``, else warns."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        for key in keys:
            pub = self.get(key)
            while not pub.matching_status:
                if loop.time() > deadline:
                    if required:
                        raise ZslamError(f"no subscriber for {key} after {timeout:.0f} s")
                    log.warning("no subscriber for %s yet after %.0f s: publishing anyway", key, timeout)
                    return False
                await asyncio.sleep(0.01)
        return True

    def undeclare(self) -> None:
        for pub in self._pubs.values():
            with contextlib.suppress(Exception):
                pub.undeclare()
        self._pubs.clear()


TIMEOUT = object()


class Inbox:
    """A queue for the event loop fed from Zenoh callback threads: items are (key, payload bytes).

    Wake-ups are coalesced: a burst of samples costs one ``call_soon_threadsafe``, however many
    samples it holds. (One per sample was seen to fill asyncio's self-pipe, which is also the
    signal wake-up fd, so that a flood made a node deaf to SIGINT.)
    ``close()`` puts a ``None`` sentinel so a waiting reader wakes up and stops.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop):
        self.loop = loop
        self._items: collections.deque = collections.deque()
        self._lock = threading.Lock()
        self._wake_pending = False
        self._ready = asyncio.Event()

    def __len__(self) -> int:
        return len(self._items)

    def close(self) -> None:
        self._put(None)

    def notify(self) -> None:
        """Wake the reader without an item (it sees ``TIMEOUT``); callable from any thread."""
        self._put(TIMEOUT)

    def drain(self) -> list:
        """Everything already queued (sentinels skipped), without waiting."""
        with self._lock:
            items = [i for i in self._items if i is not None and i is not TIMEOUT]
            self._items.clear()
        return items

    async def next(self, timeout: float | None = None):
        """The next item, ``None`` once closed, or ``TIMEOUT`` if nothing came within timeout."""
        while True:
            with self._lock:
                if self._items:
                    return self._items.popleft()
                self._ready.clear()
            try:
                await asyncio.wait_for(self._ready.wait(), timeout)
            except TimeoutError:
                return TIMEOUT

    def _wake(self) -> None:
        with self._lock:
            self._wake_pending = False
        self._ready.set()

    def _put(self, item) -> None:
        with self._lock:
            self._items.append(item)
            if self._wake_pending:
                return
            self._wake_pending = True
        try:
            self.loop.call_soon_threadsafe(self._wake)
        except RuntimeError:  # loop closed during shutdown
            pass

    def on_sample(self, sample: zenoh.Sample) -> None:
        self._put((str(sample.key_expr), sample.payload.to_bytes()))

    def subscribe(self, session: zenoh.Session, key: str):
        return session.declare_subscriber(key, self.on_sample)


WINDOW = 128  # messages a source may send on a key ahead of a consumer's acknowledged count
ACK_EVERY = 32  # a consumer acknowledges at least this often (and whenever it runs dry)


class Acker:
    """A consumer's half of flow control: counts the messages it has taken off each key and
    publishes the counts on ``{ns}/ack/{node}``. Thread-safe."""

    def __init__(self, session: zenoh.Session, keys, node: str, every: int = ACK_EVERY):
        self.keys = keys
        self.node = node
        self.every = every
        self._pub = declare_publisher(session, keys.ack(node), "Ack")
        self._counts: dict[str, int] = {}
        self._lock = threading.Lock()
        self._seq = 0
        self._unsent = 0
        # a source that waits re-asks for the counts, so no lost ack can stall it
        self._queryable = session.declare_queryable(keys.ack(node), self._on_query)

    def received(self, key: str, drained: bool = False, count: int = 1) -> None:
        """``count`` messages taken off ``key`` (a full key; keys outside the namespace are
        ignored); ``drained``: nothing else is waiting, so acknowledge now (see :meth:`idle`)."""
        suffix = self.keys.suffix(key)
        if suffix is None:
            return
        with self._lock:
            self._counts[suffix] = self._counts.get(suffix, 0) + count
            self._unsent += count
            due = self._unsent >= self.every or drained
        if due:
            self.send()

    def idle(self) -> None:
        """Nothing is waiting to be taken: acknowledge what was taken since the last ack."""
        if self._unsent:
            self.send()

    def _message(self) -> bytes:
        msg = Ack(stamp_ns=0, seq=self._seq, node=self.node, received=dict(self._counts))
        self._seq += 1
        return encode(msg)

    def send(self) -> None:
        with self._lock:
            self._unsent = 0
            self._pub.put(self._message())

    def _on_query(self, query) -> None:
        with self._lock:
            data = self._message()
        with contextlib.suppress(Exception):
            query.reply(self.keys.ack(self.node), data)

    def undeclare(self) -> None:
        for entity in (self._queryable, self._pub):
            with contextlib.suppress(Exception):
                entity.undeclare()


class FlowControl:
    """A source's half of flow control: before each put on a key, wait until every consumer of
    that key has acknowledged all but ``window`` of the messages sent on it, so no queue between
    them ever holds more than the window, however slow or paused the consumer is. A consumer
    whose liveliness token goes away is an error (its data would be lost), never a timeout; with
    ``grace`` > 0 only once it has stayed away that long (a restarted consumer comes back and
    resumes from the recorder, acknowledging again from where the last one was).

    ``consumers`` maps a node name to the key suffixes it consumes (e.g. ``{"estimator": ["odom"]}``).
    """

    def __init__(self, session: zenoh.Session, keys, consumers: dict[str, list[str]], window: int = WINDOW,
                 grace: float = 0.0):
        self.keys = keys
        self.window = window
        self.consumers = {n: set(s) for n, s in consumers.items()}
        self.sent: dict[str, int] = {}
        self._acked = {n: {} for n in self.consumers}
        self._seen_alive: set[str] = set()
        self.gone: set[str] = set()
        self._gone_since: dict[str, float] = {}
        self.grace = grace
        self._session = session
        self._loop = asyncio.get_running_loop()
        self._changed = asyncio.Event()
        self._decoder = msgspec.json.Decoder(Ack)
        self._subs = []
        if self.consumers:
            self._subs.append(session.declare_subscriber(keys.ns + "/ack/*", self._on_ack))
            self._subs.append(session.liveliness().declare_subscriber(keys.ns + "/alive/*", self._on_alive,
                                                                     history=True))

    def _wake(self) -> None:
        with contextlib.suppress(RuntimeError):
            self._loop.call_soon_threadsafe(self._changed.set)

    def _on_ack(self, sample: zenoh.Sample) -> None:
        if self._merge(sample.payload.to_bytes()):
            self._wake()

    def _merge(self, data: bytes) -> bool:
        try:
            ack = self._decoder.decode(data)
        except (msgspec.ValidationError, msgspec.DecodeError):
            return False
        counts = self._acked.get(ack.node)
        if counts is None:
            return False
        for suffix, n in ack.received.items():
            if n > counts.get(suffix, 0):
                counts[suffix] = n
        return True

    def _ask(self, nodes: list[str]) -> None:
        """Query the lagging consumers' current counts (a lost ack must not stall the source)."""
        for node in nodes:
            for reply in self._session.get(self.keys.ack(node), timeout=1.0):
                if reply.ok is not None:
                    self._merge(reply.ok.payload.to_bytes())

    def _on_alive(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr).rsplit("/", 1)[-1]
        if name not in self.consumers:
            return
        if sample.kind == zenoh.SampleKind.PUT:
            self._seen_alive.add(name)
            self.gone.discard(name)
        elif name in self._seen_alive:
            self.gone.add(name)
            self._gone_since[name] = time.monotonic()
            self._wake()

    def _lagging(self, suffix: str, ahead: int) -> list[str]:
        n = self.sent.get(suffix, 0)
        return [c for c, keys in self.consumers.items()
                if suffix in keys and n - self._acked[c].get(suffix, 0) > ahead]

    async def _wait(self, suffix: str, ahead: int, stop: asyncio.Event | None) -> bool:
        while True:
            lagging = self._lagging(suffix, ahead)
            if not lagging:
                return True
            now = time.monotonic()
            dead = [c for c in lagging if c in self.gone and now - self._gone_since[c] >= self.grace]
            if dead:
                raise ZslamError(f"{', '.join(dead)} went away with {suffix} messages not taken")
            if stop is not None and stop.is_set():
                return False
            self._changed.clear()
            try:
                await asyncio.wait_for(self._changed.wait(), 0.5)
            except TimeoutError:
                await asyncio.to_thread(self._ask, lagging)

    async def before_put(self, key: str, stop: asyncio.Event | None = None) -> bool:
        """Wait for room to put one message on ``key``; False if ``stop`` was set meanwhile."""
        suffix = self.keys.suffix(key)
        if not await self._wait(suffix, self.window - 1, stop):
            return False
        self.sent[suffix] = self.sent.get(suffix, 0) + 1
        return True

    async def drained(self, stop: asyncio.Event | None = None) -> bool:
        """Wait until every consumer has taken everything sent (before an end-of-stream marker:
        then a seq the consumer lacks was lost, not late). False if ``stop`` was set meanwhile."""
        for suffix in list(self.sent):
            if not await self._wait(suffix, 0, stop):
                return False
        return True

    def close(self) -> None:
        for s in self._subs:
            with contextlib.suppress(Exception):
                s.undeclare()


class NodeContext:
    """What a node's body gets: its session, keys, inbox, stop event and liveliness switch."""

    def __init__(self, name: str, session: zenoh.Session, keys, loop: asyncio.AbstractEventLoop,
                 express: bool = False, low_latency_config: zenoh.Config | None = None):
        self.name = name
        self.session = session
        self._low_latency_config = low_latency_config
        self._low_latency_session: zenoh.Session | None = None
        self.keys = keys
        self.inbox = Inbox(loop)
        self.stop = asyncio.Event()
        self.pubs = Publishers(session, express)
        self._token = None
        self._subs = []

    def subscribe(self, key: str) -> None:
        self._subs.append(self.inbox.subscribe(self.session, key))

    @property
    def published(self) -> bool:
        """Whether this node has put any message."""
        return self.pubs.published or (self._low_latency_session is not None and self._small_pubs.published)

    def small_message_publishers(self) -> Publishers:
        """Publishers for small fixed-size messages (under 64 KiB, e.g. a pose) on a second session
        that offers the low-latency transport, when this node is a client of a router; else the
        node's own publishers."""
        if self._low_latency_config is None:
            return self.pubs
        if self._low_latency_session is None:
            self._low_latency_session = open_session(self._low_latency_config)
            self._small_pubs = Publishers(self._low_latency_session, express=True)
        return self._small_pubs

    def request_stop(self) -> None:
        if not self.stop.is_set():
            log.info("stop requested")
        self.stop.set()
        self.inbox.close()

    def ready(self) -> None:
        """Declare the liveliness token: call once the node's subscribers exist."""
        self._token = self.session.liveliness().declare_token(self.keys.alive(self.name))

    async def wait_for_nodes(self, names, timeout: float = 60.0) -> None:
        """Wait until the named nodes hold their liveliness tokens (they are ready)."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout
        missing = set(names)
        while missing:
            replies = await asyncio.to_thread(
                lambda: list(self.session.liveliness().get(self.keys.ns + "/alive/*", timeout=1.0)))
            alive = {str(r.ok.key_expr).rsplit("/", 1)[-1] for r in replies if r.ok is not None}
            missing -= alive
            if missing and (self.stop.is_set() or loop.time() > deadline):
                raise ZslamError(f"nodes not ready after {timeout:.0f} s: {', '.join(sorted(missing))}")
            if missing:
                await asyncio.sleep(0.02)

    def close(self) -> None:
        for sub in self._subs:
            with contextlib.suppress(Exception):
                sub.undeclare()
        self.pubs.undeclare()
        if self._token is not None:
            with contextlib.suppress(Exception):
                self._token.undeclare()
        if self._low_latency_session is not None:
            self._small_pubs.undeclare()
            self._low_latency_session.close()
        self.session.close()


def low_latency_config(mode: str, connect, args) -> zenoh.Config | None:
    """The config of the second session a client node puts its small messages on (the pose),
    offering Zenoh's low-latency transport; None where there is none: a peer, a user's own Zenoh
    config, or ``--throughput``, where every output goes batched on the node's one session (a
    flat-out replay, whose router offers no low-latency link: there a second session only adds an
    unbatched put per estimate, and the replay ran 13-20% slower)."""
    if mode != "client" or args.zenoh_config or getattr(args, "throughput", False):
        return None
    return zenoh_config("client", connect, (), low_latency=True)


async def run_node(name: str, args, body) -> int:
    """Open the session, install SIGINT/SIGTERM, run ``body(ctx)`` and close everything."""
    from schemas import Keys

    keys = Keys(args.ns)
    connect = args.connect or ([] if args.listen or args.zenoh_config else [DEFAULT_ENDPOINT])
    mode = "client" if connect and not args.listen else "peer"
    conf = zenoh_config(mode, connect, args.listen, args.zenoh_config)
    session = await asyncio.to_thread(open_session, conf)
    loop = asyncio.get_running_loop()
    ctx = NodeContext(name, session, keys, loop, express=getattr(args, "express", False),
                      low_latency_config=low_latency_config(mode, connect, args))
    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, ctx.request_stop)
    watch_parent(ctx.request_stop)  # a node its launcher started ends with it, never an orphan
    try:
        return await body(ctx)
    finally:
        # zenoh-python has no flush: closing right after the last puts was seen to lose the
        # tail of a stream still queued for sending, so a node that published lingers first.
        if ctx.published:
            await asyncio.sleep(LINGER_S)
        ctx.close()
