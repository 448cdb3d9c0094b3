"""``zslam plot``: a static PNG of a run from the same :class:`~zslam.evaluate.Evaluation` as
``zslam eval``: map with trajectories, landmarks and 2-sigma ellipses; position error and NEES."""

import pathlib

import numpy as np

from schemas.errors import ZslamError
from slamcore.consistency import chi2_bounds
from slamcore.consistency import covariance_ellipse as ellipse
from zslam.common import require_viz


def add_arguments(parser) -> None:
    parser.add_argument("log")
    parser.add_argument("--out", required=True, help="PNG file to write")
    parser.add_argument("--width", type=int, default=1600, help="pixels (default 1600)")
    parser.add_argument("--height", type=int, default=900, help="pixels (default 900)")
    parser.add_argument("--dpi", type=int, default=100, help=f"the text's scale, {DPI[0]} to {DPI[1]} (default 100)")


def run(args) -> int:
    require_viz("matplotlib", "matplotlib", "plot")
    return _plot(args)


MAX_PIXELS = 16384  # a side of the PNG (matplotlib refuses 2^23; this is 1 GB of RGBA at 16384^2)
DPI = (10, 2000)


def _plot(args) -> int:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.gridspec import GridSpec

    from nodes.mcapwriter import check_writable
    from zslam.evaluate import Evaluation

    for name in ("width", "height"):
        if getattr(args, name) <= 0:
            raise ZslamError(f"--{name} must be a positive number of pixels, got {getattr(args, name)}")
        if getattr(args, name) > MAX_PIXELS:
            raise ZslamError(f"--{name} must be at most {MAX_PIXELS} pixels, got {getattr(args, name)}")
    if not DPI[0] <= args.dpi <= DPI[1]:  # the text's scale: fonts fail below, memory runs out far above
        raise ZslamError(f"--dpi must be {DPI[0]} to {DPI[1]}, got {args.dpi}")
    out = pathlib.Path(args.out)
    check_writable(out)
    ev = Evaluation(args.log, require_truth=False)
    name = pathlib.Path(args.log).stem
    fig = plt.figure(figsize=(args.width / args.dpi, args.height / args.dpi), dpi=args.dpi)
    gs = GridSpec(2, 2, width_ratios=[3, 2], figure=fig)
    ax = fig.add_subplot(gs[:, 0])
    if ev.has_truth:
        ax.plot(ev.truth[:, 1], ev.truth[:, 2], color="tab:green", lw=1.2, label="truth")
    ax.plot(ev.est[:, 0], ev.est[:, 1], color="tab:blue", lw=1.2, label="estimate")
    if len(ev.dr):
        ax.plot(ev.dr[:, 1], ev.dr[:, 2], color="0.6", lw=0.8, ls="--", label="dead reckoning")
    if ev.true_landmarks:
        xy = np.array(list(ev.true_landmarks.values()))
        ax.scatter(xy[:, 0], xy[:, 1], marker="x", color="0.3", s=30, label="true landmarks", zorder=3)
    lms = ev.final_map
    if lms:
        ax.scatter([lm.x for lm in lms], [lm.y for lm in lms], color="tab:red", s=12, label="estimated landmarks",
                   zorder=4)
        for lm in lms:
            ring = ellipse((lm.x, lm.y), [[lm.covariance[0], lm.covariance[1]], [lm.covariance[1], lm.covariance[2]]])
            ax.plot(ring[:, 0], ring[:, 1], color="tab:red", lw=0.6)
    ring = ellipse(ev.est[-1, :2], ev.est_cov[-1, :2, :2])
    ax.plot(ring[:, 0], ring[:, 1], color="tab:blue", lw=1.0)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"{name}: map and trajectories (ellipses 2 sigma)")
    ax.legend(loc="best", fontsize=8)
    ax.grid(alpha=0.3)
    t = (ev.est_t - ev.est_t[0]) / 1e9
    ax_e = fig.add_subplot(gs[0, 1])
    ax_n = fig.add_subplot(gs[1, 1], sharex=ax_e)
    if ev.has_truth:
        ax_e.plot(t, ev.position_errors(), color="tab:blue", lw=0.8)
        ax_e.set_ylabel("position error [m]")
        ax_n.semilogy(t, np.maximum(ev.nees(), 1e-6), color="tab:purple", lw=0.6, label="NEES")
        lo, hi = chi2_bounds(3, 1)
        ax_n.axhspan(lo, hi, color="tab:green", alpha=0.15, label="95% bounds (3 dof)")
        ax_n.set_ylabel("pose NEES")
    else:  # no pose truth (a real run): how sure the filter is, and how well its sightings fit
        ax_e.plot(t, np.sqrt(ev.est_cov[:, 0, 0] + ev.est_cov[:, 1, 1]), color="tab:blue", lw=0.8)
        ax_e.set_ylabel("position sigma [m] (no truth)")
        nis_t = (ev.nis[:, 0] - ev.est_t[0]) / 1e9
        ax_n.semilogy(nis_t, np.maximum(ev.nis[:, 1], 1e-6), color="tab:purple", lw=0.6, label="NIS / dof")
        ax_n.axhline(1.0, color="tab:green", lw=0.8, label="expected 1")
        ax_n.set_ylabel("NIS per dof")
    ax_n.set_ylim(bottom=1e-2)
    ax_n.legend(loc="upper right", fontsize=8)
    ax_e.grid(alpha=0.3)
    ax_n.set_xlabel("time [s]")
    ax_n.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out, dpi=args.dpi)
    plt.close(fig)
    print(f"wrote {out} ({args.width}x{args.height})")
    return 0
