"""``zslam import``: real datasets converted to the project's messages and MCAP layout.

- UTIAS MRCLAM (one robot): commanded (v, omega) rows become Odometry covering the interval up to
  the next row, split at measurement times so every scan sees the odometry up to its stamp;
  measurement rows at one time become one RangeBearingScan (barcodes mapped to subjects through
  Barcodes.dat; other robots and unknown barcodes dropped and counted); Vicon ground truth goes to
  ``truth/pose`` where the run has it, and the landmark ground truth to ``truth/landmarks``.
  Stamps are the dataset's times in ns. The robot's systematic errors (command lag, odometry
  scales and curvature, the camera's latency, depth-for-distance range, bearing offset and scale)
  and the declared noise come from a calibration file (``zslam calibrate``, fitted against Vicon
  on another run), from an explicit in-sample fit, or from documented nominal values; which one
  is recorded in the metadata and the file itself attached to the log.
- Victoria Park (GTSAM text format): pose increments become unicycle Odometry (one pose step =
  ``step`` seconds of logical time), each landmark sighting a one-observation scan whose range and
  bearing sigmas come from the sighting's own covariance.
"""

import hashlib
import math
import pathlib
import re
import sys
from dataclasses import dataclass, field
from decimal import Decimal, InvalidOperation

import msgspec
import numpy as np

from nodes.mcapwriter import McapRecorder, check_writable
from nodes.support import namespace_argument
from schemas import (
    Keys,
    LandmarkLayout,
    LandmarkPoint,
    Odometry,
    Pose2D,
    RangeBearing,
    RangeBearingScan,
    encode,
)
from schemas.calibration import (
    NOMINAL_MRCLAM,
    Calibration,
    CameraCalibration,
    FittedOn,
    OdometryCalibration,
    calibration_toml,
    load_calibration,
    toml_value,
)
from schemas.errors import CalibrationError, DatasetError, ZslamError
from schemas.messages import MAX_TIME_S
from slamcore.angles import interpolate_poses, wrap_angle
from slamcore.calibration import (
    camera_calibration,
    camera_latency,
    command_lag,
    corrected_sighting,
    noise_sigmas,
    odometry_scales,
    residual_figures,
    windows,
)
from slamcore.models import check_noise_windows


@dataclass
class ImportResult:
    messages: list = field(default_factory=list)  # (key, message), in stamp order per stream
    counts: dict = field(default_factory=dict)
    scenario_toml: str = ""
    name: str = ""
    calibration_source: str = ""  # which calibration was applied, for the user and the metadata
    attachments: list = field(default_factory=list)  # (name, media type, bytes) written with the log

    def count(self, what: str, n: int = 1) -> None:
        self.counts[what] = self.counts.get(what, 0) + n


def _rows(path: pathlib.Path, ncols: int, progress=None):
    """Numeric rows of a whitespace table (``#`` comments skipped): (line number, raw strings)."""
    with _open(path) as f:
        for lineno, line in _lines(f, path):
            s = line.strip()
            if not s or s.startswith("#"):
                continue
            parts = s.split()
            if len(parts) != ncols:
                hint = " (columns are separated by whitespace, not commas)" if "," in s else ""
                raise DatasetError(f"{path.name}:{lineno}: expected {ncols} columns, got {len(parts)}{hint}")
            for p in parts:
                try:
                    if not math.isfinite(float(p)):
                        raise ValueError
                except ValueError:
                    raise DatasetError(f"{path.name}:{lineno}: not a finite number: {p!r}") from None
            if progress and lineno % 20000 == 0:
                progress(lineno)
            yield lineno, parts


def _open(path: pathlib.Path):
    try:
        return open(path, "rb")
    except OSError as exc:
        raise DatasetError(f"cannot read {path}: {exc.strerror}") from None


def _lines(f, path: pathlib.Path):
    """(line number, text) of a file read as bytes: a line that is not UTF-8 is named; a byte
    order mark (a Windows editor's) is not part of the first line."""
    for lineno, raw in enumerate(f, 1):
        try:
            yield lineno, raw.decode("utf-8-sig" if lineno == 1 else "utf-8")
        except UnicodeDecodeError:
            raise DatasetError(f"{path.name}:{lineno}: not text (bytes that are not UTF-8)") from None


def _ns(text: str, path, lineno) -> int:
    try:
        t = Decimal(text)
    except InvalidOperation:
        raise DatasetError(f"{path.name}:{lineno}: bad time {text!r}") from None
    if not 0 <= t < MAX_TIME_S:
        raise DatasetError(f"{path.name}:{lineno}: time {text} s out of range [0, {MAX_TIME_S:.0f})")
    return int(t * 1_000_000_000)


@dataclass
class MrclamRun:
    """One robot's tables of an MRCLAM run, as logged (stamps in ns, nothing corrected yet)."""

    name: str  # e.g. mrclam9-robot1, from the dataset directory
    directory: pathlib.Path
    robot: int
    landmarks: dict  # subject -> (x, y), the landmarks' Vicon positions
    truth_path: pathlib.Path | None  # RobotK_Groundtruth.dat, None where the run has none
    gt_t: np.ndarray | None
    gt: np.ndarray | None
    scans: dict  # logged stamp -> [(range, bearing, subject)]
    od_t: list
    od_u: list
    counts: dict


def _whole(text: str, what: str) -> int:
    """An id written as an integer, or as a number with no fraction ("5.0"); ValueError if not."""
    try:
        return int(text)
    except ValueError:
        pass
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not value.is_integer():
        raise ValueError(f"{what} {text!r} is not a whole number")
    return int(value)


def _id(text: str, path: pathlib.Path, lineno: int, what: str) -> int:
    """:func:`_whole`, its error naming the file and line."""
    try:
        return _whole(text, what)
    except ValueError as exc:
        raise DatasetError(f"{path.name}:{lineno}: {exc}") from None


def _id_table(path: pathlib.Path, ncols: int, what: str, rows: str) -> dict:
    """The rows of a table keyed by the id in its first column, each id once: id -> (line, rest);
    ``rows``: what the rows are, for the error of a table with none."""
    out: dict = {}
    for lineno, (key, *rest) in _rows(path, ncols):
        k = _id(key, path, lineno, what)
        if k in out:
            raise DatasetError(f"{path.name}:{lineno}: {what} {k} listed again (first on line {out[k][0]})")
        out[k] = (lineno, rest)
    if not out:
        raise DatasetError(f"{path}: no {rows} rows")
    return out


def read_landmark_truth(path) -> dict:
    """An MRCLAM Landmark_Groundtruth.dat: subject -> (x, y)."""
    rows = _id_table(pathlib.Path(path), 5, "subject", "landmark")
    return {s: (float(x), float(y)) for s, (_, (x, y, _sx, _sy)) in rows.items()}


def read_barcodes(path: pathlib.Path) -> dict:
    """An MRCLAM Barcodes.dat: barcode -> subject, each barcode and each subject once."""
    by_subject = _id_table(path, 2, "subject", "barcode")
    barcodes: dict = {}
    for subject, (lineno, (code,)) in by_subject.items():
        b = _id(code, path, lineno, "barcode")
        if b in barcodes:
            raise DatasetError(f"{path.name}:{lineno}: barcode {b} is also subject {barcodes[b]}'s")
        barcodes[b] = subject
    return barcodes


def run_name(directory: pathlib.Path, robot: int) -> str:
    """mrclamN-robotK for a directory named like MRCLAM_DatasetN, else the directory's name."""
    m = re.search(r"dataset_?(\d+)$", directory.resolve().name, re.IGNORECASE)
    base = f"mrclam{m.group(1)}" if m else re.sub(r"[^a-z0-9_.-]+", "-", directory.resolve().name.lower())
    return f"{base}-robot{robot}"


def read_mrclam(directory, robot: int, progress=None) -> MrclamRun:
    """The tables of robot ``robot``; its Vicon truth only where RobotK_Groundtruth.dat exists."""
    d = pathlib.Path(directory)
    if not d.is_dir():
        raise DatasetError(f"not a directory: {d}")
    counts: dict = {}
    count = lambda what: counts.__setitem__(what, counts.get(what, 0) + 1)
    barcode_to_subject = read_barcodes(d / "Barcodes.dat")
    landmarks = read_landmark_truth(d / "Landmark_Groundtruth.dat")
    robot_subjects = set(barcode_to_subject.values()) - set(landmarks)

    def table(name, ncols):
        path = d / f"Robot{robot}_{name}.dat"
        return path, list(_rows(path, ncols, progress))

    gt_path = d / f"Robot{robot}_Groundtruth.dat"
    gt_t = gt = None
    if gt_path.exists():
        gt_t, gt = [], []
        for lineno, (t, x, y, th) in table("Groundtruth", 4)[1]:
            ns = _ns(t, gt_path, lineno)
            if gt_t and ns <= gt_t[-1]:
                count("ground truth rows timed at or before the row before (dropped)")
                continue
            gt_t.append(ns)
            gt.append((float(x), float(y), wrap_angle(float(th))))
        if len(gt_t) < 2:
            raise DatasetError(f"{gt_path.name}: fewer than two ground-truth rows")
        gt_t, gt = np.array(gt_t), np.array(gt)
    od_path, od_rows = table("Odometry", 3)
    ms_path, ms_rows = table("Measurement", 4)

    scans: dict[int, list[tuple[float, float, int]]] = {}
    for lineno, (t, code, r, b) in ms_rows:
        ns = _ns(t, ms_path, lineno)
        subject = barcode_to_subject.get(_id(code, ms_path, lineno, "barcode"))
        if subject is None:
            count("measurements of an unknown barcode (misread, dropped)")
        elif subject in robot_subjects:
            count("measurements of another robot (dropped)")
        elif subject not in landmarks:
            count("measurements of a subject with no ground truth (dropped)")
        elif float(r) <= 0:
            count("measurements with range <= 0 (dropped)")
        else:
            scans.setdefault(ns, []).append((float(r), wrap_angle(float(b)), subject))
    if not scans:
        raise DatasetError(f"{ms_path.name}: no usable measurement row ({len(ms_rows)} rows, all dropped: "
                           f"{', '.join(f'{k} {v}' for k, v in counts.items()) or 'none'})")
    od_t, od_u = [], []
    for lineno, (t, v, w) in od_rows:
        ns = _ns(t, od_path, lineno)
        if od_t and ns <= od_t[-1]:
            count("odometry rows timed at or before the row before (dropped)")
            continue
        od_t.append(ns)
        od_u.append((float(v), float(w)))
    if len(od_t) < 2:
        raise DatasetError(f"{od_path.name}: fewer than two odometry rows")
    return MrclamRun(run_name(d, robot), d, robot, landmarks, gt_path if gt_t is not None else None, gt_t, gt,
                     scans, od_t, od_u, counts)


def _intervals(od_t, od_u, scan_times) -> list:
    """Odometry rows as intervals (a, b, (v, omega)), each row held until the next, split at the
    scan times inside the span so that every scan sees the odometry up to its stamp."""
    bounds = sorted(set(od_t) | {t for t in scan_times if od_t[0] < t < od_t[-1]})
    intervals = []
    j = 0
    for a, b in zip(bounds[:-1], bounds[1:]):
        while j + 1 < len(od_t) and od_t[j + 1] <= a:
            j += 1
        intervals.append((a, b, od_u[j]))
    return intervals


def corrected_streams(run: MrclamRun, cal: Calibration) -> tuple[list, dict]:
    """(odometry intervals, scans) with the calibration applied: scans stamped when the image was
    taken, commands when they move the robot, scales, curvature and the camera's errors removed.
    Each interval is (start, end, (v, omega), (v_std, omega_std))."""
    o, c = cal.odometry, cal.camera
    latency_ns, lag_ns = round(c.latency_s * 1e9), round(o.command_lag_s * 1e9)
    camera = {"range_scale": c.range_scale, "bearing_offset": c.bearing_offset,
              "bearing_scale_error": c.bearing_scale_error}
    scans = {t - latency_ns: [(*corrected_sighting(r, b, camera), s) for r, b, s in obs]
             for t, obs in run.scans.items()}
    intervals = _intervals([t + lag_ns for t in run.od_t], run.od_u, sorted(scans))
    return [(a, b, (v * o.v_scale, w * o.omega_scale + o.curvature_per_m * v), command_sigmas(v, w, o))
            for a, b, (v, w) in intervals], scans


def command_sigmas(v: float, w: float, o: OdometryCalibration) -> tuple[float, float]:
    """(v_std, omega_std) of one logged command under the calibration ``o``."""
    if v == 0.0 and w == 0.0:
        return o.v_std_still, o.omega_std_still
    k = o.beyond_fitted_std_ratio
    return (math.hypot(o.v_std, k * max(0.0, abs(v) - o.fitted_v_max)),
            math.hypot(o.omega_std, k * max(0.0, abs(w) - o.fitted_omega_max)))


def fit_calibration(run: MrclamRun, command: str = "") -> Calibration:
    """The robot's calibration fitted against this run's Vicon truth (``zslam calibrate``)."""
    if run.gt_t is None:
        raise CalibrationError(f"calibration needs ground truth: {run.directory} has no "
                               f"Robot{run.robot}_Groundtruth.dat (calibrate on a run with Vicon, e.g. dataset 6)")
    gt_t, gt, lms = run.gt_t, run.gt, run.landmarks
    latency_ns = camera_latency(gt_t, gt, run.scans, lms)
    shifted = {t - latency_ns: obs for t, obs in run.scans.items()}
    lag_ns = command_lag(gt_t, gt, run.od_t, run.od_u)
    lagged = _intervals([t + lag_ns for t in run.od_t], run.od_u, sorted(shifted))
    v_scale, omega_scale, curvature = odometry_scales(gt_t, gt, lagged)
    camera = camera_calibration(gt_t, gt, shifted, lms)
    seen = [u for t, u in zip(run.od_t, run.od_u) if gt_t[0] <= t <= gt_t[-1]] or run.od_u
    partial = Calibration(
        fitted_on=FittedOn(dataset="partial"),
        odometry=OdometryCalibration(v_scale=v_scale, omega_scale=omega_scale, curvature_per_m=curvature,
                                     command_lag_s=lag_ns / 1e9, v_std=1.0, omega_std=1.0, v_std_still=1.0,
                                     omega_std_still=1.0, fitted_v_max=max(abs(v) for v, _ in seen) or 1e-3,
                                     fitted_omega_max=max(abs(w) for _, w in seen) or 1e-3),
        camera=CameraCalibration(latency_s=latency_ns / 1e9, **camera, range_std=1.0, bearing_std=1.0,
                                 range_std_at_0m=1.0))
    intervals, scans = corrected_streams(run, partial)
    noise = noise_sigmas(gt_t, gt, intervals, scans, lms)
    raw = residual_figures(gt_t, gt, _intervals(run.od_t, run.od_u, sorted(run.scans)), run.scans, lms)
    corrected = residual_figures(gt_t, gt, intervals, scans, lms)
    residuals = {f"{k}_raw": round(v, 6) for k, v in raw.items()}
    residuals.update({f"{k}_corrected": round(v, 6) for k, v in corrected.items()})
    sha = hashlib.sha256(run.truth_path.read_bytes()).hexdigest()
    return msgspec.structs.replace(
        partial,
        fitted_on=FittedOn(dataset=run.directory.resolve().name, robot=run.robot, ground_truth=run.truth_path.name,
                           ground_truth_sha256=sha, sightings=sum(map(len, run.scans.values())),
                           odometry_windows=len(windows(intervals, 1.0)[0]), command=command),
        odometry=msgspec.structs.replace(partial.odometry, v_std=noise["v_std"], omega_std=noise["omega_std"],
                                         v_std_still=noise["v_std_still"], omega_std_still=noise["omega_std_still"],
                                         noise_windows=noise["windows"]),
        camera=msgspec.structs.replace(partial.camera, range_std=noise["range_std"], bearing_std=noise["bearing_std"],
                                       range_std_at_0m=noise["range_std_at_0m"],
                                       range_std_per_m=noise["range_std_per_m"]),
        residuals=residuals)


def import_mrclam(directory, robot: int, progress=None, keys: Keys = Keys("zslam"),
                  calibration: Calibration | None = None, self_calibrate: bool = False) -> ImportResult:
    """One robot's run as messages. The calibration applied is ``calibration`` if given, else,
    with ``self_calibrate``, one fitted on this run's own truth (in-sample: for studying the
    calibration, not for judging the filter), else the documented nominal values. With Vicon
    truth it starts at the true first pose and writes truth/pose; without, it starts at the
    origin (the gauge) and the evaluation aligns."""
    run = read_mrclam(directory, robot, progress)
    res = ImportResult(counts=dict(run.counts))
    if calibration is not None and self_calibrate:
        raise CalibrationError("give either a calibration file or self-calibration, not both")
    if self_calibrate:
        calibration = fit_calibration(run, "in-sample (zslam import --self-calibrate)")
        res.calibration_source = f"fitted in-sample on {run.truth_path.name}"
    elif calibration is None:
        calibration = NOMINAL_MRCLAM
        res.calibration_source = "nominal (no --calibration given)"
    else:
        f = calibration.fitted_on
        res.calibration_source = f"{f.dataset} robot {f.robot}"
    res.attachments.append(("calibration.toml", "application/toml", calibration_toml(calibration).encode()))
    intervals, scans = corrected_streams(run, calibration)
    scan_times = sorted(scans)
    o, c = calibration.odometry, calibration.camera
    for k, v in (("v_scale", o.v_scale), ("omega_scale", o.omega_scale), ("curvature_per_m", o.curvature_per_m),
                 ("command_lag_s", o.command_lag_s), ("v_std", o.v_std), ("omega_std", o.omega_std),
                 ("v_std_still", o.v_std_still), ("omega_std_still", o.omega_std_still),
                 ("camera_latency_s", c.latency_s), ("range_scale", c.range_scale),
                 ("bearing_offset", c.bearing_offset), ("bearing_scale_error", c.bearing_scale_error),
                 ("range_std", c.range_std), ("bearing_std", c.bearing_std), ("range_std_at_0m", c.range_std_at_0m),
                 ("range_std_per_m", c.range_std_per_m)):
        res.counts[f"calibrated {k}"] = round(v, 5)
    start = np.zeros(3)
    if run.gt_t is not None:
        start = interpolate_poses(np.array([intervals[0][0]]), run.gt_t, run.gt)[0]
        for i, (t, p) in enumerate(zip(run.gt_t, run.gt)):
            res.messages.append((keys.truth_pose, Pose2D(stamp_ns=int(t), seq=i, x=float(p[0]), y=float(p[1]),
                                                          theta=float(p[2]))))
    first = int(run.gt_t[0]) if run.gt_t is not None else min(intervals[0][0], scan_times[0])
    res.messages.append((keys.truth_landmarks, LandmarkLayout(
        stamp_ns=first, seq=0,
        landmarks=[LandmarkPoint(id=s, x=x, y=y) for s, (x, y) in sorted(run.landmarks.items())])))
    for i, (a, b, (v, w), (v_std, w_std)) in enumerate(intervals):
        res.messages.append((keys.odom, Odometry(stamp_ns=b, seq=i, v=v, omega=w, dt=(b - a) / 1e9,
                                                 v_std=v_std, omega_std=w_std)))
    for i, t in enumerate(scan_times):
        res.messages.append((keys.scan, RangeBearingScan(
            stamp_ns=t, seq=i, observations=[
                RangeBearing(range=r, bearing=b, landmark_id=s,
                             range_std=math.hypot(c.range_std_at_0m, c.range_std_per_m * r))
                for r, b, s in scans[t]],
            range_std=c.range_std, bearing_std=c.bearing_std)))
    res.count("odometry messages", len(intervals))
    beyond = sum(1 for v, w in run.od_u if abs(v) > o.fitted_v_max or abs(w) > o.fitted_omega_max)
    if beyond:
        res.count("odometry rows beyond the calibrated range (noise widened)", beyond)
    res.count("scans", len(scan_times))
    res.count("observations", sum(len(v) for v in scans.values()))
    res.count("ground truth poses", 0 if run.gt_t is None else len(run.gt_t))
    res.name = run.name
    res.scenario_toml = _scenario_toml(run.name, start, {"v_std": o.v_std, "omega_std": o.omega_std,
                                                         "range_std": c.range_std, "bearing_std": c.bearing_std},
                                       noise_windows=noise_window_ratios(o))
    return res


# The prior 1-sigma [rad/s] of the turn-rate bias an MRCLAM import's estimator keeps as a state
# (estimator.turn_bias_std): what the calibration did not remove, or what changed since the day
# it was fitted on. Chosen on dataset 6 against iSAM2's causal estimate (0.01, 0.02 and 0.05
# tried; 0.02 put every robot within 1.1x of it), judged on datasets 1, 4 and 9.
MRCLAM_TURN_BIAS_STD = 0.02


def noise_window_ratios(o: OdometryCalibration) -> list[tuple[float, float, float]]:
    """The estimator's odometry_noise_windows from a calibration: each window's sigmas over the
    messages' (the largest), windows with no fit left out."""
    ratios = [(w, min(1.0, v / o.v_std), min(1.0, om / o.omega_std))
              for w, v, om in o.noise_windows if v > 0 and om > 0]
    try:
        check_noise_windows(ratios)
    except ValueError as exc:
        raise CalibrationError(f"calibration odometry.noise_windows: {exc}") from None
    return ratios


def _scenario_toml(name: str, start, cal: dict, gate_prob: float = 0.999, noise_windows=()) -> str:
    """An MRCLAM import's scenario. Its estimator re-anchors on the causal solve after each repair
    (estimator.reanchor_on_repair): on the validation runs its map is over 0.2 m at 1 of 75 cuts
    through the runs against 8 without, and every final map is within 0.2 m (README, Estimators)."""
    return f"""# written by zslam import: estimator settings for this dataset
name = "{name}"

[robot]
initial_pose = [{float(start[0])!r}, {float(start[1])!r}, {float(start[2])!r}]

[estimator]
v_std = {float(cal['v_std'])!r}
omega_std = {float(cal['omega_std'])!r}
range_std = {float(cal['range_std'])!r}
bearing_std = {float(cal['bearing_std'])!r}
initial_pose_std = [0.01, 0.01, 0.01]
gate_prob = {gate_prob!r}
turn_bias_std = {MRCLAM_TURN_BIAS_STD!r}
odometry_noise_windows = {toml_value(list(noise_windows))}
reanchor_on_repair = true
"""


def _reals(texts) -> list[float]:
    out = []
    for t in texts:
        try:
            out.append(float(t))
        except ValueError:
            raise ValueError(f"not a number: {t!r}") from None
    return out


def import_victoria_park(path, step_s: float = 0.1, progress=None, keys: Keys = Keys("zslam"),
                         odometry_noise_scale: float = 3.0) -> ImportResult:
    """``odometry_noise_scale`` multiplies the file's odometry sigmas. They are a smoother's
    (0.01 m and 0.002 rad per step); with them as they are the EKF diverges after ~70 s and its gate
    then rejects 78% of all sightings; at 3x it keeps 99.7% and its NIS stays below 1."""
    path = pathlib.Path(path)
    if not (math.isfinite(step_s) and 1e-6 <= step_s <= 3600):
        raise DatasetError(f"--step must be in [1e-6, 3600] s, got {step_s}")
    if not (math.isfinite(odometry_noise_scale) and odometry_noise_scale > 0):
        raise DatasetError(f"--odometry-noise-scale must be > 0, got {odometry_noise_scale}")
    res = ImportResult()
    f = _open(path)
    step_ns = int(round(step_s * 1e9))
    odom_seq = scan_seq = at_pose = 0  # at_pose: sightings so far from the current pose
    last_pose = 0
    with f:
        for lineno, line in _lines(f, path):
            parts = line.split()
            if not parts or parts[0].startswith("#"):
                continue
            kind = parts[0]
            try:
                if kind == "ODOMETRY":
                    if len(parts) != 12:
                        raise ValueError(f"ODOMETRY needs 11 fields, got {len(parts) - 1}")
                    i, j = _whole(parts[1], "pose"), _whole(parts[2], "pose")
                    dx, dy, dth, cxx, _cxy, _cxt, cyy, _cyt, ctt = _reals(parts[3:])
                    if i != last_pose:  # pose and landmark ids share one space: j need not be i + 1
                        raise ValueError(f"odometry {i}->{j} does not continue from pose {last_pose}")
                    if not all(map(math.isfinite, (dx, dy, dth, cxx, cyy, ctt))):
                        raise ValueError("non-finite number")
                    if min(cxx, cyy, ctt) <= 0:
                        raise ValueError("odometry variances must be > 0")
                    # exact arc with chord (dx, dy) at half the turn: v dt = |chord| / sinc(dth/2)
                    h = 0.5 * dth
                    sinc = 1.0 - h * h / 6.0 if abs(h) < 1e-4 else math.sin(h) / h
                    dist = math.copysign(math.hypot(dx, dy), dx) / sinc
                    res.messages.append((keys.odom, Odometry(
                        stamp_ns=(odom_seq + 1) * step_ns, seq=odom_seq, v=dist / step_s, omega=dth / step_s, dt=step_s,
                        v_std=odometry_noise_scale * math.sqrt(max(cxx, cyy)) / step_s,
                        omega_std=odometry_noise_scale * math.sqrt(ctt) / step_s)))
                    odom_seq += 1
                    last_pose = j
                    at_pose = 0
                elif kind == "LANDMARK":
                    if len(parts) != 8:
                        raise ValueError(f"LANDMARK needs 7 fields, got {len(parts) - 1}")
                    i, lid = _whole(parts[1], "pose"), _whole(parts[2], "landmark")
                    x, y, cxx, _cxy, cyy = _reals(parts[3:])
                    if i != last_pose:
                        raise ValueError(f"sighting from pose {i} but the last pose is {last_pose}")
                    r = math.hypot(x, y)
                    if not (r > 0 and math.isfinite(r)):
                        raise ValueError("range must be > 0")
                    if not (min(cxx, cyy) > 0 and math.isfinite(max(cxx, cyy))):
                        raise ValueError("sighting variances must be finite and > 0")
                    # one observation per scan, 1 ns apart, so each carries its own sigmas
                    res.messages.append((keys.scan, RangeBearingScan(
                        stamp_ns=odom_seq * step_ns + 1 + at_pose, seq=scan_seq,
                        observations=[RangeBearing(range=r, bearing=math.atan2(y, x), landmark_id=lid)],
                        range_std=math.sqrt(max(cxx, cyy)), bearing_std=math.sqrt(max(cxx, cyy)) / r)))
                    scan_seq += 1
                    at_pose += 1
                else:
                    raise ValueError(f"unknown record {kind!r}")
            except ValueError as exc:
                raise DatasetError(f"{path.name}:{lineno}: {exc}") from None
            if progress and lineno % 2000 == 0:
                progress(lineno)
    if odom_seq == 0 or scan_seq == 0:
        raise DatasetError(f"{path.name}: no {'ODOMETRY' if odom_seq == 0 else 'LANDMARK'} records")
    res.count("odometry messages", odom_seq)
    res.count("scans", scan_seq)
    res.count("odometry noise scale", odometry_noise_scale)
    res.scenario_toml = """# written by zslam import: Victoria Park (noise declared per message)
name = "victoria-park"

[estimator]
gate_prob = 0.9999
map_period = 10.0
"""
    return res


def write_import(res: ImportResult, out, keys: Keys, source: str, command_line: str) -> None:
    """Write an import as an MCAP log in the project's layout, streams in stamp order. It is
    written beside ``out`` and renamed into place once finished, so a failed import never leaves
    a finished-looking file."""
    from schemas.scenario import parse_scenario
    from zslam.common import run_metadata

    meta = run_metadata(parse_scenario(res.scenario_toml), res.scenario_toml, command_line, keys.ns)
    meta["source"] = source
    meta["import_counts"] = ";".join(f"{k}={v}" for k, v in res.counts.items())
    if res.calibration_source:
        meta["calibration"] = res.calibration_source
    out = pathlib.Path(out)
    partial = out.with_name(out.name + ".partial")
    rec = McapRecorder(partial, keys, meta,
                       [("scenario.toml", "application/toml", res.scenario_toml.encode()), *res.attachments])
    done = False
    try:
        rank = {keys.truth_landmarks: 0, keys.truth_pose: 1, keys.odom: 2, keys.scan: 3}
        order = sorted(range(len(res.messages)),
                       key=lambda i: (res.messages[i][1].stamp_ns, rank[res.messages[i][0]], res.messages[i][1].seq))
        for n, i in enumerate(order):
            key, msg = res.messages[i]
            rec.write(key, encode(msg), msg.stamp_ns, msg.seq)
            if n % 5000 == 4999:
                rec.flush()
        done = True
    finally:
        rec.finish()
        if done:
            partial.replace(out)
        else:
            partial.unlink(missing_ok=True)


def add_arguments(parser) -> None:
    parser.description = ("Datasets: 'mrclam DIR --robot K' (UTIAS MRCLAM), 'victoria-park FILE' (GTSAM text "
                          "format). Malformed input is refused with file, line and reason.")
    parser.add_argument("dataset", choices=["mrclam", "victoria-park"])
    parser.add_argument("path", help="MRCLAM dataset directory, or the Victoria Park text file")
    parser.add_argument("--robot", type=int, default=1, help="mrclam: robot number 1..5")
    cal = parser.add_mutually_exclusive_group()
    cal.add_argument("--calibration", metavar="FILE",
                     help="mrclam: apply this calibration (from 'zslam calibrate'); without it, and without "
                          "--self-calibrate, the documented nominal values (schemas/calibration.py) are used")
    cal.add_argument("--self-calibrate", action="store_true",
                     help="mrclam: fit the calibration on this run's own Vicon truth (in-sample: scores made "
                          "with it are optimistic)")
    parser.add_argument("--step", type=float, default=0.1, help="victoria-park: seconds of logical time per pose")
    parser.add_argument("--odometry-noise-scale", type=float, default=3.0,
                        help="victoria-park: factor on the file's odometry sigmas (default 3)")
    parser.add_argument("--out", required=True, help="MCAP file to write")
    parser.add_argument("--ns", default="zslam", type=namespace_argument,
                        help="key namespace of the log (default: zslam)")


def run(args) -> int:
    from zslam import common

    keys = Keys(args.ns)
    check_writable(pathlib.Path(args.out))  # before reading the files, not after
    progress = common.Progress(f"reading {pathlib.Path(args.path).name}", 0, " lines")
    tick = lambda n: progress.update(n)
    try:
        if args.dataset == "mrclam":
            if not 1 <= args.robot <= 5:
                raise ZslamError("--robot must be 1..5")
            calibration = load_calibration(args.calibration) if args.calibration else None
            res = import_mrclam(args.path, args.robot, tick, keys, calibration, args.self_calibrate)
        else:
            res = import_victoria_park(args.path, args.step, tick, keys, args.odometry_noise_scale)
    finally:
        progress.close()
    write_import(res, args.out, keys, f"{args.dataset}:{args.path}", " ".join(["zslam", *sys.argv[1:]]))
    for k, v in res.counts.items():
        print(f"  {k}: {v}")
    if args.dataset == "mrclam":
        print(f"calibration: {res.calibration_source}")
        if not res.counts.get("ground truth poses"):
            print(f"no Robot{args.robot}_Groundtruth.dat: no truth/pose written; the run starts at the origin "
                  "(the gauge), so score it with 'zslam eval' on the map and NIS")
    print(f"wrote {args.out} ({res.name})" if res.name else f"wrote {args.out}")
    return 0
