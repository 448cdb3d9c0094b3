"""The viewer node (``zslam launch --view``): everything under ``{ns}/**`` streamed live into
Rerun, through the same :class:`~nodes.visual.RerunLogger` as ``zslam view``. It spawns the Rerun
viewer when there is a display and saves an .rrd file otherwise."""

import logging
import pathlib

from nodes.runtime import TIMEOUT
from nodes.visual import RerunLogger, has_display, open_recording
from schemas import EndOfStream, Header, SchemaError, decode

log = logging.getLogger("zslam.viewer")


async def run(ctx, rrd: str | None) -> int:
    keys = ctx.keys
    target = None if (has_display() and not rrd) else pathlib.Path(rrd or f"logs/{keys.ns.replace('/', '_')}.rrd")
    rec = open_recording(keys.ns, target)
    logger = RerunLogger(rec, keys.ns)
    ctx.subscribe(keys.all)
    ctx.ready()
    awaited: dict[str, int] = {}  # estimator stream key -> its last seq, from the end markers
    last_seen: dict[str, int] = {}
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
            logger.on_message(key, data)
            try:
                if key == eos_key:
                    eos = decode(EndOfStream, data)
                    awaited[f"{keys.ns}/{eos.stream}"] = eos.last_seq
                elif key in streams:
                    last_seen[key] = max(last_seen.get(key, -1), decode(Header, data).seq)
            except SchemaError:
                continue
            # an end marker can overtake the last messages of its stream: wait for them too
            if streams <= awaited.keys() and all(last_seen.get(k, -1) >= awaited[k] for k in streams):
                break
    finally:
        logger.paths()
        rec.flush()
        if target is not None:
            rec.disconnect()
            log.info("wrote %s (no display: open it with `rerun FILE` where there is one)", target)
    return 0
