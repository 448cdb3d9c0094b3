"""The recorder node: everything under ``{ns}/**`` into an MCAP file, flushed at least every
``flush_period`` seconds, finished cleanly on SIGINT/SIGTERM or once the expected end-of-stream
markers have arrived. What it has written it acknowledges on ``ack/recorder`` (flow control), and
the acknowledgements themselves are not recorded: they depend on timing."""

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
    queries: list = []  # recorder/inputs queries, answered on the loop, in order with the writes

    def on_query(query) -> None:
        queries.append(query)
        ctx.inbox.notify()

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
            if item is not TIMEOUT:
                key, data = item
                if key.startswith(ack_prefix):
                    continue
                if key.startswith(estimate_prefix) and _repeated(key, data, estimate_last):
                    acker.received(key, drained=not len(ctx.inbox))
                    continue  # a resumed estimator and the one before it both sent this estimate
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
                if expect_eos and complete():
                    log.info("all expected streams ended")
                    break
            while queries:
                _answer_inputs(queries.pop(0), rec, out_path, keys)
            now = time.monotonic()
            if now - last_flush >= flush_period:
                rec.flush()
                last_flush = now
    finally:
        queryable.undeclare()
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
    """Reply to ``recorder/inputs``: every odom and scan recorded so far, in the order recorded,
    and the last seq recorded on each estimate key, read back from the file (flushed first), so
    the recorder holds no copy of its inputs. Replies are numbered parts of JSON."""
    try:
        rec.flush()
        inputs, last_seq = [], {}
        for topic, seq, data in read_back(out_path):
            if topic in (keys.odom, keys.scan):
                inputs.append((topic, data.decode()))
            elif topic.startswith(keys.ns + "/estimate/"):
                last_seq[topic] = max(seq, last_seq.get(topic, -1))
        parts = max(1, -(-len(inputs) // REPLY_BATCH))
        for part in range(parts):
            body = {"part": part, "parts": parts, "inputs": inputs[part * REPLY_BATCH:(part + 1) * REPLY_BATCH]}
            if part == 0:
                body["last_seq"] = last_seq
            query.reply(keys.recorder_inputs, json.dumps(body).encode())
        log.info("served %d recorded inputs to a resuming estimator", len(inputs))
    except Exception as exc:  # the query fails, the recording goes on
        log.warning("cannot serve the recorded inputs: %s", exc)
        with contextlib.suppress(Exception):
            query.reply_err(str(exc).encode())
    finally:
        query.drop()


def _is_final(diag: bytes) -> bool:
    try:
        return json.loads(diag).get("final") is True
    except (ValueError, AttributeError):
        return False
