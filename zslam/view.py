"""``zslam view``: a log as a Rerun recording (opens the viewer where there is a display, else
writes an .rrd file), through the same :class:`~nodes.rerun_logger.RerunLogger` as the live viewer."""

import pathlib

from nodes.mcapwriter import check_writable
from nodes.rerun_logger import RerunLogger, has_display, open_recording
from schemas.errors import ZslamError
from zslam.common import Progress, require_viz
from zslam.logread import read_log


def write_rerun(path, rrd: pathlib.Path | None) -> dict[str, int]:
    """Replay a log's messages in stamp order into a Rerun recording; returns rows per entity."""
    contents = read_log(path)
    ns = next((t[: -len("/estimate/pose")] for t in contents.channels if t.endswith("/estimate/pose")), None)
    if ns is None:
        raise ZslamError(f"{path} has no estimate/pose channel to show")
    rec = open_recording(pathlib.Path(path).stem, rrd)
    logger = RerunLogger(rec, ns)
    progress = Progress("view", len(contents.messages), " messages")
    for i, (topic, _, _, data) in enumerate(sorted(contents.messages, key=lambda m: (m[1], m[2]))):
        logger.on_message(topic, data)
        if i % 2000 == 0:
            progress.update(i)
    progress.close()
    logger.paths()
    rec.flush()
    if rrd is not None:
        rec.disconnect()
    return logger.logged


def add_arguments(parser) -> None:
    parser.description = ("Map with true/estimated trajectories, landmarks and 2-sigma ellipses, the observations "
                          "of each step as rays, and NIS, NEES, position error and landmark count over sim time. "
                          "Needs the viz extra (rerun-sdk).")
    parser.add_argument("log")
    parser.add_argument("--rrd", help="write this .rrd instead of opening the viewer")


def run(args) -> int:
    require_viz("rerun", "rerun-sdk", "view")
    return _view(args)


def _view(args) -> int:
    if has_display() and not args.rrd:
        write_rerun(args.log, None)
        print("opened the Rerun viewer")
        return 0
    rrd = pathlib.Path(args.rrd or pathlib.Path(args.log).with_suffix(".rrd"))
    check_writable(rrd)
    write_rerun(args.log, rrd)
    why = "" if args.rrd else " (no display here: open it with `rerun FILE` where there is one)"
    print(f"wrote {rrd}{why}")
    return 0


