"""The viewer node (``zslam launch --view``): everything under ``{ns}/**`` streamed live into
Rerun, through the same :class:`~nodes.rerun_logger.RerunLogger` as ``zslam view``. It spawns the Rerun
viewer when there is a display and saves an .rrd file otherwise."""

import logging
import pathlib

from nodes.reorder import CompletionTracker
from nodes.rerun_logger import RerunLogger, has_display, open_recording
from nodes.runtime import TIMEOUT, Acker
from schemas import EndOfStream, Header, SchemaError, decode

log = logging.getLogger("zslam.viewer")


async def run(ctx, rrd: str | None) -> int:
    keys = ctx.keys
    target = None if (has_display() and not rrd) else pathlib.Path(rrd or f"logs/{keys.ns.replace('/', '_')}.rrd")
    rec = open_recording(keys.ns, target)
    logger = RerunLogger(rec, keys.ns)
    acker = Acker(ctx.session, keys, "viewer")  # flow control: the sources wait for a slow viewer
    ctx.subscribe(keys.all)
    ctx.ready()
    tracker = CompletionTracker()  # the estimator's streams, against its end markers
    eos_key = keys.eos("estimator")
    streams = {f"{keys.ns}/{s}" for s in ("estimate/pose", "estimate/map", "estimate/stats")}
    try:
        while True:
            item = await ctx.inbox.next(timeout=0.5)
            if item is None:
                for key, data in ctx.inbox.drain():
                    logger.on_message(key, data)
                break
            if item is TIMEOUT:
                continue
            key, data = item
            if key.startswith(keys.ns + "/ack/"):
                continue
            logger.on_message(key, data)
            acker.received(key, drained=not len(ctx.inbox))
            try:
                if key == eos_key:
                    eos = decode(EndOfStream, data)
                    tracker.ended(f"{keys.ns}/{eos.stream}", eos.last_seq)
                elif key in streams:
                    tracker.seen(key, decode(Header, data).seq)
            except SchemaError:
                continue
            if tracker.complete(streams):
                break
    finally:
        acker.undeclare()
        logger.paths()
        rec.flush()
        if target is not None:
            rec.disconnect()
            log.info("wrote %s (no display: open it with `rerun FILE` where there is one)", target)
    return 0
