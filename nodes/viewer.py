"""The viewer node (``zslam launch --view``): everything under ``{ns}/**`` streamed live into
Rerun, through the same :class:`~nodes.visual.RerunLogger` as ``zslam view``. It spawns the Rerun
viewer when there is a display and saves an .rrd file otherwise."""

import logging
import pathlib

from nodes.runtime import TIMEOUT
from nodes.visual import RerunLogger, has_display, open_recording
from schemas import EndOfStream, SchemaError, decode

log = logging.getLogger("zslam.viewer")


async def run(ctx, rrd: str | None) -> int:
    keys = ctx.keys
    target = None if (has_display() and not rrd) else pathlib.Path(rrd or f"logs/{keys.ns.replace('/', '_')}.rrd")
    rec = open_recording(keys.ns, target)
    logger = RerunLogger(rec, keys.ns)
    ctx.subscribe(keys.all)
    ctx.ready()
    ended: set[str] = set()
    eos_key = keys.eos("estimator")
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
            logger.on_message(key, data)
            if key == eos_key:
                try:
                    ended.add(decode(EndOfStream, data).stream)
                except SchemaError:
                    pass
                if {"estimate/pose", "estimate/map", "estimate/stats"} <= ended:
                    break
    finally:
        logger.paths()
        rec.flush()
        if target is not None:
            rec.disconnect()
            log.info("wrote %s (no display: open it with `rerun FILE` where there is one)", target)
    return 0
