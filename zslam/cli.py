"""The ``zslam`` command: one entry point for launching, running single nodes, replaying,
comparing and inspecting logs. Errors are one line on stderr with a non-zero exit code."""

import argparse
import importlib.metadata
import os
import sys
import traceback

from nodes.support import DEFAULT_ENDPOINT, setup_logging
from schemas.errors import ZslamError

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


# command -> (module, one line for `zslam --help`); each module has add_arguments(parser) and run(args)
COMMANDS = {
    "launch": ("zslam.launch", "run the whole pipeline as separate processes"),
    "node": ("zslam.node", "run one node process (what launch starts)"),
    "router": ("zslam.router", "run a standalone Zenoh router for nodes on several hosts"),
    "certs": ("zslam.certs", "create a test CA, certificates and a Zenoh config for mutual TLS"),
    "acl": ("zslam.acl", "write Zenoh configs in which each node has exactly the rights it needs"),
    "scenarios": ("zslam.scenarios", "list the scenarios that launch can run by name"),
    "schema": ("zslam.schema", "print the JSON Schema of a message type"),
    "echo": ("zslam.echo", "print live messages on a key as JSON lines"),
    "get": ("zslam.get", "query the estimator's full state (or another queryable) once"),
    "replay": ("zslam.replay", "feed a log's inputs to a fresh estimator and record the result"),
    "smooth": ("zslam.smooth", "re-estimate a whole logged run at once (offline smoother)"),
    "diff": ("zslam.diff", "compare the estimates of two logs byte for byte (exit 0 same, 1 different, 2 trouble)"),
    "calibrate": ("zslam.calibrate", "fit a robot's calibration against ground truth, as a file for import"),
    "import": ("zslam.importers", "convert a real dataset to a zslam log"),
    "eval": ("zslam.evaluate", "score a log against its ground truth (ATE, landmarks, NEES)"),
    "export-tum": ("zslam.export_tum", "write TUM trajectory files (for evo_ape)"),
    "view": ("zslam.view", "a Rerun recording of a log (opens the viewer, or writes .rrd)"),
    "plot": ("zslam.plot", "a static PNG: map, trajectories, ellipses, error and NEES"),
    "info": ("zslam.info", "channels, counts, time span and metadata of a log"),
}


def _parser(argv) -> argparse.ArgumentParser:
    """The parser; only the command named in ``argv`` is imported to add its arguments, so that a
    command loads what it needs and nothing more (no Zenoh for offline ones)."""
    p = argparse.ArgumentParser(prog="zslam", description="Filter-based SLAM over Zenoh, logged to MCAP.",
                                epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("-v", "--verbose", action="store_true", help="debug logging of zslam, tracebacks of errors")
    p.add_argument("--version", action="version", version=f"zslam {_version()}")
    sub = p.add_subparsers(dest="command", metavar="COMMAND", required=True)
    chosen = next((a for a in argv if not a.startswith("-")), None)
    for name, (module, help_line) in COMMANDS.items():
        parser = sub.add_parser(name, help=help_line, description=help_line)
        if name == chosen:
            command = importlib.import_module(module)
            command.add_arguments(parser)
            parser.set_defaults(run=command.run)
    return p


def main(argv=None) -> int:
    """Run one command. A :class:`ZslamError` is one line on stderr and exit code 2 (with -v,
    also its traceback); any other exception is a bug: its traceback and exit code 1."""
    argv = sys.argv[1:] if argv is None else argv
    args = _parser(argv).parse_args(argv)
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
    except BrokenPipeError:  # the reader went away (``zslam eval LOG | head``): nothing more to say
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit's flush
        return 141
    except Exception:  # a bug: show where
        traceback.print_exc()
        print("zslam: internal error (the traceback above is a bug: please report it)", file=sys.stderr)
        return 1
