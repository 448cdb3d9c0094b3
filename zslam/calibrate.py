"""``zslam calibrate mrclam DIR --robot K --out FILE.toml``: a robot's calibration fitted against
a run's Vicon truth (odometry scales, curvature and lag; camera latency, range scale, bearing
offset and scale; noise sigmas), written as a reviewable, versioned file for
``zslam import --calibration`` on the robot's other runs."""

import pathlib
import sys

from schemas.calibration import calibration_toml
from schemas.errors import ZslamError


def add_arguments(parser) -> None:
    parser.description = ("Fits a robot's systematic errors and noise against a run's ground truth and writes them "
                          "as a TOML file with what they were fitted on and the residuals before and after. "
                          "Apply it to the robot's runs without Vicon: zslam import mrclam DIR --robot K "
                          "--calibration FILE.")
    parser.add_argument("dataset", choices=["mrclam"])
    parser.add_argument("path", help="MRCLAM dataset directory with RobotK_Groundtruth.dat (e.g. dataset 6)")
    parser.add_argument("--robot", type=int, default=1, help="robot number 1..5")
    parser.add_argument("--out", required=True, help="calibration file to write (TOML)")


def run(args) -> int:
    from nodes.mcapwriter import check_writable
    from zslam import common
    from zslam.importers import fit_calibration, read_mrclam

    if not 1 <= args.robot <= 5:
        raise ZslamError("--robot must be 1..5")
    check_writable(pathlib.Path(args.out))  # before the fit, not after
    progress = common.Progress(f"reading {pathlib.Path(args.path).name}", 0, " lines")
    try:
        run_ = read_mrclam(args.path, args.robot, lambda n: progress.update(n))
    finally:
        progress.close()
    print(f"fitting robot {args.robot} against {args.path}/Robot{args.robot}_Groundtruth.dat ...", flush=True)
    cal = fit_calibration(run_, " ".join(["zslam", *sys.argv[1:]]))
    out = pathlib.Path(args.out)
    partial = out.with_name(out.name + ".partial")
    try:
        partial.write_text(calibration_toml(cal))
        partial.replace(out)
    except OSError as exc:
        partial.unlink(missing_ok=True)
        raise ZslamError(f"cannot write {out}: {exc.strerror}") from None
    r = cal.residuals
    print(f"  bearing residual {r['bearing_std_raw']:.4f} -> {r['bearing_std_corrected']:.4f} rad, "
          f"range median {r['range_median_raw']:+.3f} -> {r['range_median_corrected']:+.3f} m, "
          f"heading over 1 s {r['heading_std_1s_raw']:.4f} -> {r['heading_std_1s_corrected']:.4f} rad")
    if "bearing_std_consecutive_corrected" in r:
        print(f"  sensor error new between consecutive sightings 5 cm apart: range "
              f"{r['range_std_consecutive_corrected']:.4f} of {r['range_std_corrected']:.4f} m, bearing "
              f"{r['bearing_std_consecutive_corrected']:.4f} of {r['bearing_std_corrected']:.4f} rad "
              f"(the rest is shared by nearby views)")
    (short, v0, w0), (long, v1, w1) = cal.odometry.noise_windows[0], cal.odometry.noise_windows[-1]
    print(f"  odometry sigmas fitted over {short:g}s / {long:g}s windows: speed {v0:.4f} / {v1:.4f}, turn rate "
          f"{w0:.4f} / {w1:.4f} (the largest is the messages' sigma; an import has the estimator take the "
          f"short-term ones between close sightings)")
    print(f"wrote {out}")
    return 0
