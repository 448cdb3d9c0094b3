"""The ``zslam`` command: one entry point for launching, running single nodes, replaying,
comparing and inspecting logs. Errors are one line on stderr with a non-zero exit code."""

import argparse
import asyncio
import importlib.metadata
import json
import sys
import traceback

from nodes.support import DEFAULT_ENDPOINT, add_zenoh_arguments, setup_logging
from schemas.errors import ZslamError
from schemas.scenario import ASSOCIATIONS

EPILOG = f"""Nodes connect to {DEFAULT_ENDPOINT} unless --connect says otherwise.
Examples:
  zslam scenarios                        the scenarios launch can run by name
  zslam launch                           run the default scenario, log to logs/<UTC>.mcap
  zslam launch --rate 0 --out run.mcap   as fast as possible
  zslam echo estimate/pose               print live estimates as JSON lines
  zslam get                              the estimator's full state (mean, covariance) once
  zslam replay run.mcap --out again.mcap && zslam diff run.mcap again.mcap
  zslam smooth run.mcap --out smooth.mcap && zslam eval smooth.mcap
"""


def _version() -> str:
    try:
        return importlib.metadata.version("zslam")
    except importlib.metadata.PackageNotFoundError:
        return "unknown"


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="zslam", description="Filter-based SLAM over Zenoh, logged to MCAP.",
                                epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging of zslam, tracebacks of errors")
    p.add_argument("--version", action="version", version=f"zslam {_version()}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)

    la = sub.add_parser("launch", help="run the whole pipeline as separate processes",
                        description="Start router, recorder, estimator, sensor and sim; stop them in order; "
                                    "print a summary. Exits non-zero naming a node that failed.")
    la.add_argument("scenario", nargs="?", default=None, help="scenario file or name (default: default)")
    la.add_argument("--duration", type=float, help="sim seconds to run (default: the scenario's)")
    la.add_argument("--rate", type=float, default=1.0, help="sim time per real time; 0 = as fast as possible")
    la.add_argument("--out", help="MCAP file to write (default: logs/<UTC timestamp>.mcap)")
    la.add_argument("--view", action="store_true", help="also stream the run live to Rerun (viz extra)")
    la.add_argument("--rrd", help="with --view: save the live recording here instead of spawning the viewer")
    la.add_argument("--no-foxglove", action="store_true",
                    help="do not add the trajectory/map channels in Foxglove's schemas to the log")
    la.add_argument("--association", choices=ASSOCIATIONS,
                    help="estimator's data association (default: the scenario's)")
    add_zenoh_arguments(la)
    la.set_defaults(run=_launch)

    nd = sub.add_parser("node", help="run one node process (what launch starts)")
    nd.add_argument("name", choices=["sim", "sensor", "estimator", "recorder", "viewer"])
    nd.add_argument("--scenario", help="scenario file or name (default: default)")
    nd.add_argument("--rate", type=float, default=1.0, help="sim: sim time per real time (0: flat out)")
    nd.add_argument("--duration", type=float, help="sim: override the scenario duration")
    nd.add_argument("--wait-for", action="append", default=[], metavar="NODE",
                    help="sim: start once this node is ready (its liveliness token exists; repeatable)")
    nd.add_argument("--out", help="recorder: MCAP file to write")
    nd.add_argument("--expect-eos", action="append", default=[], metavar="NODE:STREAM",
                    help="recorder: finish once these end-of-stream markers arrived")
    nd.add_argument("--expect-final-diag", action="append", default=[], metavar="NODE",
                    help="recorder: also wait for this node's final diagnostics")
    nd.add_argument("--command-line", default="", help="recorder: command line to store in the metadata")
    nd.add_argument("--foxglove", action="store_true", help="recorder: add channels in Foxglove's schemas")
    nd.add_argument("--rrd", help="viewer: save to this .rrd instead of spawning the Rerun viewer")
    nd.add_argument("--association", choices=ASSOCIATIONS, help="estimator: association policy")
    nd.add_argument("--flow", action="append", default=[], metavar="NODE=KEY[,KEY]",
                    help="sim, sensor: flow control, stay a window ahead of NODE's acknowledged count of "
                         "these keys (repeatable; launch sets it)")
    nd.add_argument("--slow-ms", type=float, default=0.0, help=argparse.SUPPRESS)  # test hook: estimator
    add_zenoh_arguments(nd)
    nd.set_defaults(run=_node)

    sc = sub.add_parser("schema", help="print the JSON Schema of a message type")
    sc.add_argument("name", nargs="?", help="message type (default: list them)")
    sc.set_defaults(run=_schema)

    ec = sub.add_parser("echo", help="print messages on a key as JSON lines")
    ec.add_argument("key", help="key expression under --ns, e.g. estimate/pose or '**' (a key already starting "
                                "with the namespace is taken as is)")
    ec.add_argument("--count", type=int, help="stop after this many messages")
    add_zenoh_arguments(ec)
    ec.set_defaults(run=_echo)

    gt = sub.add_parser("get", help="query a queryable once (the estimator's full state) and print the replies",
                        description="Prints each reply as a JSON line. estimate/state holds the full mean, "
                                    "covariance (row-major) and landmark ids at the estimator's latest stamp.")
    gt.add_argument("key", nargs="?", default="estimate/state", help="key under --ns (default: estimate/state)")
    gt.add_argument("--timeout", type=float, default=10.0, help="seconds to wait for replies (default 10)")
    add_zenoh_arguments(gt)
    gt.set_defaults(run=_get)

    sl = sub.add_parser("scenarios", help="list the scenarios that launch can run by name")
    sl.set_defaults(run=_scenarios)

    rp = sub.add_parser("replay", help="feed a log's inputs to a fresh estimator and record the result",
                        description="Takes only the odom and scan channels of LOG; the estimator config comes "
                                    "from the scenario stored in the log, or --scenario, or the defaults.")
    rp.add_argument("log")
    rp.add_argument("--out", help="MCAP to write (default: logs/<LOG stem>.replay.mcap)")
    rp.add_argument("--rate", type=float, default=0.0, help="pace by stamps at this rate; 0 = as fast as possible")
    rp.add_argument("--in-process", action="store_true", help="run the estimator code in this process, no Zenoh")
    rp.add_argument("--scenario", help="scenario file or name whose [estimator] section to use")
    rp.add_argument("--association", choices=ASSOCIATIONS, help="override the association policy")
    rp.add_argument("--jitter-window", type=int, default=0, help=argparse.SUPPRESS)  # test hook
    rp.add_argument("--estimator-slow-ms", type=float, default=0.0, help=argparse.SUPPRESS)  # test hook
    add_zenoh_arguments(rp)
    rp.set_defaults(run=_replay, ns=None)

    sm = sub.add_parser("smooth", help="re-estimate a whole logged run at once (offline smoother)",
                        description="Runs the log's inputs through the estimator, then solves for every pose "
                                    "and landmark at once (Levenberg-Marquardt over odometry and sightings, "
                                    "outliers gated out), seeded by the filter. Writes the inputs, ground truth "
                                    "and one smoothed estimate/pose per filter estimate (with marginal "
                                    "covariance) and the smoothed estimate/map; score it with zslam eval.")
    sm.add_argument("log")
    sm.add_argument("--out", help="MCAP to write (default: logs/<LOG stem>.smoothed.mcap)")
    sm.add_argument("--scenario", help="scenario file or name whose [estimator] section to use")
    sm.add_argument("--association", choices=ASSOCIATIONS, help="override the association policy")
    sm.set_defaults(run=_smooth)

    df = sub.add_parser("diff", help="compare the estimates of two logs byte for byte (exit 0 identical, 1 not)")
    df.add_argument("a")
    df.add_argument("b")
    df.set_defaults(run=_diff)

    im = sub.add_parser("import", help="convert a real dataset to a zslam log",
                        description="Datasets: 'mrclam DIR --robot K' (UTIAS MRCLAM), 'victoria-park FILE' "
                                    "(GTSAM text format). Malformed input is refused with file, line and reason.")
    im.add_argument("dataset", choices=["mrclam", "victoria-park"])
    im.add_argument("path", help="MRCLAM dataset directory, or the Victoria Park text file")
    im.add_argument("--robot", type=int, default=1, help="mrclam: robot number 1..5")
    im.add_argument("--step", type=float, default=0.1, help="victoria-park: seconds of logical time per pose")
    im.add_argument("--odometry-noise-scale", type=float, default=3.0,
                    help="victoria-park: factor on the file's odometry sigmas (default 3, see the note in --help)")
    im.add_argument("--out", required=True, help="MCAP file to write")
    im.add_argument("--ns", default="zslam", help="key namespace of the log (default: zslam)")
    im.set_defaults(run=_import)

    ev = sub.add_parser("eval", help="score a log against its ground truth (ATE, landmarks, NEES)")
    ev.add_argument("log")
    ev.add_argument("--json", action="store_true", help="one JSON object")
    ev.set_defaults(run=_eval)

    tum = sub.add_parser("export-tum", help="write TUM trajectory files (for evo_ape)")
    tum.add_argument("log")
    tum.add_argument("--out-dir", required=True)
    tum.set_defaults(run=_export_tum)

    vw = sub.add_parser("view", help="a Rerun recording of a log (opens the viewer, or writes .rrd)",
                        description="Map with true/estimated trajectories, landmarks and 2-sigma ellipses, "
                                    "the observations of each step as rays, and NIS, NEES, position error "
                                    "and landmark count over sim time. Needs the viz extra (rerun-sdk).")
    vw.add_argument("log")
    vw.add_argument("--rrd", help="write this .rrd instead of opening the viewer")
    vw.set_defaults(run=_view)

    pl = sub.add_parser("plot", help="a static PNG: map, trajectories, ellipses, error and NEES")
    pl.add_argument("log")
    pl.add_argument("--out", required=True, help="PNG file to write")
    pl.add_argument("--width", type=int, default=1600, help="pixels (default 1600)")
    pl.add_argument("--height", type=int, default=900, help="pixels (default 900)")
    pl.add_argument("--dpi", type=int, default=100)
    pl.set_defaults(run=_plot)

    info = sub.add_parser("info", help="channels, counts, time span and metadata of a log")
    info.add_argument("log")
    info.add_argument("--json", action="store_true", help="machine-readable output")
    info.set_defaults(run=_info)
    return p


def _launch(args) -> int:
    from zslam.launch import launch

    return asyncio.run(launch(args))


def _node(args) -> int:
    from nodes.runtime import run_node
    from nodes.support import parse_flow
    from zslam import common

    path, scenario, text = common.load(args.scenario)
    if args.name == "sim":
        from nodes import sim

        if args.duration is not None:
            scenario.duration = args.duration
        flow = parse_flow(args.flow)
        body = lambda ctx: sim.run(ctx, scenario, args.rate, args.wait_for, flow)  # noqa: E731
    elif args.name == "sensor":
        from nodes import sensor

        flow = parse_flow(args.flow)
        body = lambda ctx: sensor.run(ctx, scenario, flow)  # noqa: E731
    elif args.name == "estimator":
        from threadpoolctl import threadpool_limits

        from nodes import estimator

        threadpool_limits(1)  # one BLAS thread: the pipeline's processes share the cores
        cfg = scenario.estimator
        if args.association:
            cfg.association = args.association
        body = lambda ctx: estimator.run(ctx, cfg, scenario.robot.initial_pose, slow_ms=args.slow_ms)  # noqa: E731
    elif args.name == "viewer":
        try:
            from nodes import viewer
        except ImportError:
            raise ZslamError("the viewer needs rerun-sdk: pip install 'zslam[viz]'") from None
        body = lambda ctx: viewer.run(ctx, args.rrd)  # noqa: E731
    else:
        from nodes import recorder

        if not args.out:
            raise ZslamError("recorder needs --out FILE.mcap")
        meta = common.run_metadata(scenario, text, args.command_line, args.ns)
        attachments = [(path.name, "application/toml", text.encode())]
        body = lambda ctx: recorder.run(ctx, args.out, meta, attachments, args.expect_eos,  # noqa: E731
                                        foxglove=args.foxglove, expect_final_diag=args.expect_final_diag)
    return asyncio.run(run_node(args.name, args, body))


def _schema(args) -> int:
    from schemas import MESSAGE_TYPES, json_schema

    if not args.name:
        print("\n".join(MESSAGE_TYPES))
        return 0
    try:
        print(json.dumps(json_schema(args.name), indent=2))
    except KeyError as exc:
        raise ZslamError(exc.args[0]) from None
    return 0


def _echo(args) -> int:
    from zslam.echo import echo

    return asyncio.run(echo(args))


def _get(args) -> int:
    from zslam.echo import get

    return asyncio.run(get(args))


def _scenarios(args) -> int:
    from zslam.common import list_scenarios

    for name, path, about in list_scenarios():
        print(f"{name:<12} {about}  ({path})")
    return 0


def _replay(args) -> int:
    from zslam.replay import run

    return run(args)


def _smooth(args) -> int:
    from zslam.smooth import run

    return run(args)


def _diff(args) -> int:
    from zslam.diff import run

    return run(args)


def _import(args) -> int:
    import pathlib

    from schemas import Keys
    from zslam import common, importers

    keys = Keys(args.ns)
    progress = common.Progress(f"reading {pathlib.Path(args.path).name}", 0, " lines")
    tick = lambda n: progress.update(n)  # noqa: E731
    try:
        if args.dataset == "mrclam":
            if not 1 <= args.robot <= 5:
                raise ZslamError("--robot must be 1..5")
            res = importers.import_mrclam(args.path, args.robot, tick, keys)
        else:
            res = importers.import_victoria_park(args.path, args.step, tick, keys, args.odometry_noise_scale)
    finally:
        progress.close()
    importers.write_import(res, args.out, keys, f"{args.dataset}:{args.path}", " ".join(["zslam", *sys.argv[1:]]))
    for k, v in res.counts.items():
        print(f"  {k}: {v}")
    print(f"wrote {args.out}")
    return 0


def _eval(args) -> int:
    from zslam.evaluate import run_eval

    return run_eval(args)


def _export_tum(args) -> int:
    from zslam.evaluate import run_export_tum

    return run_export_tum(args)


def _view(args) -> int:
    try:
        import rerun  # noqa: F401

        from zslam.view import run
    except ImportError:
        raise ZslamError("zslam view needs rerun-sdk: pip install 'zslam[viz]'") from None
    return run(args)


def _plot(args) -> int:
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        raise ZslamError("zslam plot needs matplotlib: pip install 'zslam[viz]'") from None
    from zslam.plot import run

    return run(args)


def _info(args) -> int:
    from zslam.info import info

    return info(args)


def main(argv=None) -> int:
    """Run one command. A :class:`ZslamError` is one line on stderr and exit code 2 (with -v,
    also its traceback); any other exception is a bug: its traceback and exit code 1."""
    args = _parser().parse_args(argv)
    setup_logging(getattr(args, "name", None) or args.command, args.verbose)
    try:
        return args.run(args) or 0
    except ZslamError as exc:
        if args.verbose:
            traceback.print_exc()
        print(f"zslam: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130
    except Exception:  # a bug: show where
        traceback.print_exc()
        print("zslam: internal error (the traceback above is a bug: please report it)", file=sys.stderr)
        return 1
