"""``zslam export-tum LOG --out-dir D``: TUM trajectory files of a log (estimate, truth at the
estimate's stamps, dead reckoning) for ``evo_ape``."""

import pathlib

from nodes.mcapwriter import open_for_writing
from zslam.evaluate import Evaluation


def add_arguments(parser) -> None:
    parser.add_argument("log")
    parser.add_argument("--out-dir", required=True)


def run(args) -> int:
    ev = Evaluation(args.log)
    out = pathlib.Path(args.out_dir)
    for which in ("estimate", "truth", "dead_reckoning"):
        with open_for_writing(out / f"{which}.tum") as f:
            f.write(("\n".join(ev.tum_lines(which)) + "\n").encode())
    print(f"wrote estimate.tum, truth.tum (at the estimate stamps), dead_reckoning.tum to {out}")
    return 0
