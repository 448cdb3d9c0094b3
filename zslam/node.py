"""``zslam node NAME``: one pipeline process (what launch starts), on its own; it connects to the
router at the default endpoint unless told otherwise."""

import argparse
import asyncio
import os

from nodes.support import add_zenoh_arguments
from schemas.errors import ZslamError
from schemas.scenario import with_estimator
from zslam import common

NODES = ("sim", "sensor", "estimator", "recorder", "viewer")


def add_arguments(parser) -> None:
    parser.add_argument("name", choices=NODES)
    parser.add_argument("--scenario", help="scenario file or name (default: default)")
    parser.add_argument("--rate", type=float, default=1.0, help="sim: sim time per real time (0: flat out)")
    parser.add_argument("--duration", type=float, help="sim: override the scenario duration")
    parser.add_argument("--wait-for", action="append", default=[], metavar="NODE",
                        help="sim: start once this node is ready (its liveliness token exists; repeatable)")
    parser.add_argument("--out", help="recorder: MCAP file to write")
    parser.add_argument("--expect-eos", action="append", default=[], metavar="NODE:STREAM",
                        help="recorder: finish once these end-of-stream markers arrived")
    parser.add_argument("--expect-final-diag", action="append", default=[], metavar="NODE",
                        help="recorder: also wait for this node's final diagnostics")
    parser.add_argument("--command-line", default="", help="recorder: command line to store in the metadata")
    parser.add_argument("--foxglove", action="store_true", help="recorder: add channels in Foxglove's schemas")
    parser.add_argument("--rrd", help="viewer: save to this .rrd instead of spawning the Rerun viewer")
    common.add_estimator_arguments(parser)  # estimator: what it runs; recorder: stored in the metadata
    parser.add_argument("--flow", action="append", default=[], metavar="NODE=KEY[,KEY]",
                        help="sim, sensor: flow control, stay a window ahead of NODE's acknowledged count of "
                             "these keys (repeatable; launch sets it)")
    parser.add_argument("--flow-grace", type=float, default=0.0, metavar="S",
                        help="sim, sensor: a consumer that goes away may come back within S seconds (a restarted "
                             "estimator) before the run fails (default 0)")
    parser.add_argument("--resume", action="store_true",
                        help="estimator: take over a run whose estimator died: catch up on the inputs the "
                             "recorder holds, publishing only the estimates it lacks")
    parser.add_argument("--checkpoint-dir", metavar="DIR",
                        help="estimator: save its state here every --checkpoint-every inputs; --resume starts "
                             "from the newest one the recorder's estimates cover (launch makes a private one)")
    parser.add_argument("--checkpoint-every", type=int, default=1000, metavar="N",
                        help="estimator: inputs between checkpoints (default 1000)")
    parser.add_argument("--checkpoint-dir-owner", type=int, metavar="PID",
                        help="estimator: the --checkpoint-dir is a temporary one its parent PID made (launch sets "
                             "it): removed when the node ends after that parent is gone, killed or not")
    parser.add_argument("--throughput", action="store_true",
                        help="estimator: put the pose batched with the other outputs on the node's one "
                             "session, not on a low-latency link (faster flat out, slower per estimate; "
                             "`zslam replay` sets it when it runs flat out)")
    parser.add_argument("--slow-ms", type=float, default=0.0, help=argparse.SUPPRESS)  # test hook: estimator
    add_zenoh_arguments(parser)


def run(args) -> int:
    from nodes.runtime import run_node
    from nodes.support import parse_flow

    if args.zenoh_config:  # a directory of per-process configs (zslam acl): this node's own
        args.zenoh_config = common.zenoh_config_of(args.zenoh_config, args.name)
    path, scenario, text = common.load(args.scenario)
    overrides = common.estimator_overrides(args)
    scenario = with_estimator(scenario, overrides)
    store = None  # the estimator's checkpoints
    if args.name == "sim":
        from nodes import sim

        common.check_rate(args.rate)
        common.override_duration(scenario, args.duration)
        flow = parse_flow(args.flow)
        body = lambda ctx: sim.run(ctx, scenario, args.rate, args.wait_for, flow, args.flow_grace)
    elif args.name == "sensor":
        from nodes import sensor

        flow = parse_flow(args.flow)
        body = lambda ctx: sensor.run(ctx, scenario, flow, args.flow_grace)
    elif args.name == "estimator":
        from nodes import estimator
        from slamcore.blas import one_blas_thread

        one_blas_thread()  # for the process: the same bits as a replay, and the cores stay shared
        cfg = scenario.estimator
        if args.checkpoint_dir_owner is not None and not args.checkpoint_dir:
            raise ZslamError("--checkpoint-dir-owner needs --checkpoint-dir")
        store = estimator.CheckpointStore(args.checkpoint_dir, args.checkpoint_every) if args.checkpoint_dir else None
        body = lambda ctx: estimator.run(ctx, cfg, scenario.robot.initial_pose, slow_ms=args.slow_ms,
                                         resume=args.resume, checkpoints=store)
    elif args.name == "viewer":
        try:
            from nodes import viewer
        except ImportError:
            raise ZslamError("the viewer needs rerun-sdk: pip install 'zslam[viz]'") from None
        body = lambda ctx: viewer.run(ctx, args.rrd)
    else:
        from nodes import recorder

        if not args.out:
            raise ZslamError("recorder needs --out FILE.mcap")
        meta = common.run_metadata(scenario, text, args.command_line, args.ns, overrides)
        attachments = [(path.name, "application/toml", text.encode())]
        body = lambda ctx: recorder.run(ctx, args.out, meta, attachments, args.expect_eos,
                                        foxglove=args.foxglove, expect_final_diag=args.expect_final_diag)
    try:
        return asyncio.run(run_node(args.name, args, body))
    finally:  # a temporary checkpoint directory whose owner died (not one restarting this node)
        if store is not None and args.checkpoint_dir_owner is not None and os.getppid() != args.checkpoint_dir_owner:
            store.remove()
