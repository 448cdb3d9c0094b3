"""The recorder node: everything under ``{ns}/**`` into an MCAP file, flushed at least every
``flush_period`` seconds, finished cleanly on SIGINT/SIGTERM or once the expected end-of-stream
markers have arrived. What it has written it acknowledges on ``ack/recorder`` (flow control), and
the acknowledgements themselves are not recorded: they depend on timing."""

import collections
import contextlib
import json
import logging
import time

from nodes.foxglove import FoxgloveChannels
from nodes.mcapwriter import McapRecorder, read_back
from nodes.reorder import CompletionTracker
from nodes.runtime import TIMEOUT, Acker
from schemas import EndOfStream, Header, SchemaError, decode

log = logging.getLogger("zslam.recorder")


async def run(ctx, out_path: str, metadata: dict[str, str], attachments, expect_eos: list[str],
              flush_period: float = 0.5, foxglove: bool = False, expect_final_diag: list[str] = ()) -> int:
    """``expect_eos`` holds ``node:stream`` pairs, ``expect_final_diag`` node names: once all those
    end markers, every seq they announce and those nodes' final diagnostics were recorded, the
    file is finished. ``foxglove`` adds trajectory and map channels in Foxglove's schemas."""
    keys = ctx.keys
    rec = McapRecorder(out_path, keys, metadata, attachments, FoxgloveChannels(keys) if foxglove else None)
    pending = set(expect_eos)
    eos_prefix = keys.ns + "/eos/"
    streams = CompletionTracker()
    final_diag = {keys.diag(n) for n in expect_final_diag}

    def complete() -> bool:
        return not pending and not final_diag and streams.complete()

    acker = Acker(ctx.session, keys, "recorder")
    ack_prefix = keys.ns + "/ack/"
    ctx.subscribe(keys.all)
    estimate_prefix = keys.ns + "/estimate/"
    estimate_last: dict[str, int] = {}  # the last seq recorded on each estimate key
    # recorder/inputs queries, answered on the loop once every message queued before them is
    # written: [query, messages still ahead of it]
    queries: collections.deque = collections.deque()

    def on_query(query) -> None:
        queries.append([query, len(ctx.inbox)])
        ctx.inbox.notify()

    def record(key: str, data: bytes) -> bool:
        """Write one message; True once the expected streams are complete."""
        if key.startswith(estimate_prefix) and _repeated(key, data, estimate_last):
            acker.received(key, drained=not len(ctx.inbox))
            return False  # a resumed estimator and the one before it both sent this estimate
        seq = rec.write(key, data)
        acker.received(key, drained=not len(ctx.inbox))
        if seq is not None:
            streams.seen(key, seq)
        if key in final_diag and _is_final(data):
            final_diag.discard(key)
        if expect_eos and key.startswith(eos_prefix):
            try:
                eos = decode(EndOfStream, data)
                pending.discard(f"{key[len(eos_prefix):]}:{eos.stream}")
                streams.ended(f"{keys.ns}/{eos.stream}", eos.last_seq)
            except SchemaError:
                pass
        return bool(expect_eos) and complete()

    queryable = ctx.session.declare_queryable(keys.recorder_inputs, on_query)
    ctx.ready()
    last_flush = time.monotonic()
    try:
        while True:
            item = await ctx.inbox.next(timeout=flush_period)
            if item is None:
                # stopped: keep what already arrived
                for key, data in ctx.inbox.drain():
                    if not key.startswith(ack_prefix):
                        rec.write(key, data)
                break
            for waiting in list(queries):  # (the callback thread may append meanwhile)
                waiting[1] -= 1
            if item is not TIMEOUT and not item[0].startswith(ack_prefix) and record(*item):
                log.info("all expected streams ended")
                break
            while queries and queries[0][1] <= 0:
                _answer_inputs(queries.popleft()[0], rec, out_path, keys)
            now = time.monotonic()
            if now - last_flush >= flush_period:
                rec.flush()
                last_flush = now
    finally:
        queryable.undeclare()
        for query, _ in queries:
            with contextlib.suppress(Exception):
                query.reply_err(b"the recording is finished")
            query.drop()
        acker.undeclare()
        rec.finish({"dropped_without_header": str(rec.dropped),
                    "complete": "true" if complete() else "false"})
        total = sum(rec.counts.values())
        log.info("wrote %d messages on %d channels to %s", total, len(rec.counts), out_path)
    return 0


def _repeated(key: str, data: bytes, last: dict[str, int]) -> bool:
    """Whether this estimate's seq was recorded on its key already (and note it if not)."""
    try:
        seq = decode(Header, data).seq
    except SchemaError:
        return False
    if seq <= last.get(key, -1):
        return True
    last[key] = seq
    return False


REPLY_BATCH = 2000  # inputs per reply of recorder/inputs


def _answer_inputs(query, rec: McapRecorder, out_path: str, keys) -> None:
    """Reply to ``recorder/inputs``: the odom and scan messages recorded so far, in the order
    recorded (those from the seqs the query's JSON payload names, ``{"from": {"odom": N, "scan":
    M}}``; all without one), how many were recorded on each input key, and the last seq recorded
    on each estimate key, read back from the file (flushed first), so the recorder holds no copy
    of its inputs. Replies are numbered parts of JSON."""
    try:
        start = _starts(query)
        rec.flush()
        inputs, last_seq = [], {}
        counts = {keys.odom: 0, keys.scan: 0}
        stream_of = {keys.odom: "odom", keys.scan: "scan"}
        for topic, seq, data in read_back(out_path):
            if topic in counts:
                counts[topic] += 1
                if seq >= start.get(stream_of[topic], 0):
                    inputs.append((topic, data.decode()))
            elif topic.startswith(keys.ns + "/estimate/"):
                last_seq[topic] = max(seq, last_seq.get(topic, -1))
        parts = max(1, -(-len(inputs) // REPLY_BATCH))
        for part in range(parts):
            body = {"part": part, "parts": parts, "inputs": inputs[part * REPLY_BATCH:(part + 1) * REPLY_BATCH]}
            if part == 0:
                body["last_seq"], body["counts"] = last_seq, counts
            query.reply(keys.recorder_inputs, json.dumps(body).encode())
        log.info("served %d recorded inputs to a resuming estimator", len(inputs))
    except Exception as exc:  # the query fails, the recording goes on
        log.warning("cannot serve the recorded inputs: %s", exc)
        with contextlib.suppress(Exception):
            query.reply_err(str(exc).encode())
    finally:
        query.drop()


def _starts(query) -> dict[str, int]:
    """The first seq wanted per input stream, from the query's payload (none: everything)."""
    if query.payload is None:
        return {}
    try:
        start = json.loads(query.payload.to_bytes()).get("from", {})
    except (ValueError, AttributeError):
        raise ValueError("the query's payload is not a JSON object") from None
    if not (isinstance(start, dict) and all(isinstance(v, int) for v in start.values())):
        raise ValueError('the query\'s "from" is not an object of seqs')
    return start


def _is_final(diag: bytes) -> bool:
    try:
        return json.loads(diag).get("final") is True
    except (ValueError, AttributeError):
        return False
