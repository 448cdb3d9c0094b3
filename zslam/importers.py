"""``zslam import``: real datasets converted to the project's messages and MCAP layout.

- UTIAS MRCLAM (one robot): commanded (v, omega) rows become Odometry covering the interval up to
  the next row, split at measurement times so every scan sees the odometry up to its stamp;
  measurement rows at one time become one RangeBearingScan (barcodes mapped to subjects through
  Barcodes.dat; other robots and unknown barcodes dropped and counted); Vicon ground truth goes to
  ``truth/pose`` and the landmark ground truth to ``truth/landmarks``. Stamps are the dataset's
  times in ns. The robot's systematic errors (command lag, odometry scales and curvature, the
  camera's depth-for-distance range and its bearing offset and scale) and the declared noise are
  calibrated from the data itself against its ground truth, as a lab calibrates a robot, and
  recorded in the metadata (``zslam info`` shows them).
- Victoria Park (GTSAM text format): pose increments become unicycle Odometry (one pose step =
  ``step`` seconds of logical time), each landmark sighting a one-observation scan whose range and
  bearing sigmas come from the sighting's own covariance.
"""

import math
import pathlib
import sys
from dataclasses import dataclass, field
from decimal import Decimal, InvalidOperation

import numpy as np

from nodes.mcapwriter import McapRecorder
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
from schemas.errors import DatasetError, ZslamError
from slamcore.angles import interpolate_poses, wrap_angle
from slamcore.calibration import (
    camera_calibration,
    camera_latency,
    command_lag,
    corrected_sighting,
    noise_sigmas,
    odometry_scales,
)


@dataclass
class ImportResult:
    messages: list = field(default_factory=list)  # (key, message), in stamp order per stream
    counts: dict = field(default_factory=dict)
    scenario_toml: str = ""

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
                raise DatasetError(f"{path.name}:{lineno}: expected {ncols} columns, got {len(parts)}")
            for p in parts:
                try:
                    if not math.isfinite(float(p)):
                        raise ValueError
                except ValueError:
                    raise DatasetError(f"{path.name}:{lineno}: not a finite number: {p!r}") from None
            if progress and lineno % 20000 == 0:
                progress(lineno)
            yield lineno, parts


MAX_TIME_S = 2**62 / 1e9  # ~146 years: what an int64 nanosecond stamp holds with room to spare


def _open(path: pathlib.Path):
    try:
        return open(path, "rb")
    except OSError as exc:
        raise DatasetError(f"cannot read {path}: {exc.strerror}") from None


def _lines(f, path: pathlib.Path):
    """(line number, text) of a file read as bytes: a line that is not UTF-8 is named."""
    for lineno, raw in enumerate(f, 1):
        try:
            yield lineno, raw.decode("utf-8")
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


def import_mrclam(directory, robot: int, progress=None, keys: Keys = Keys("zslam")) -> ImportResult:
    d = pathlib.Path(directory)
    if not d.is_dir():
        raise DatasetError(f"not a directory: {d}")
    res = ImportResult()
    barcode_to_subject = {int(float(b)): int(float(s)) for _, (s, b) in _rows(d / "Barcodes.dat", 2)}
    landmarks = {}
    for _, (s, x, y, _sx, _sy) in _rows(d / "Landmark_Groundtruth.dat", 5):
        landmarks[int(float(s))] = (float(x), float(y))
    if not landmarks:
        raise DatasetError(f"{d / 'Landmark_Groundtruth.dat'}: no landmark rows")
    robot_subjects = set(barcode_to_subject.values()) - set(landmarks)

    def table(name, ncols):
        path = d / f"Robot{robot}_{name}.dat"
        return path, list(_rows(path, ncols, progress))

    gt_path, gt_rows = table("Groundtruth", 4)
    od_path, od_rows = table("Odometry", 3)
    ms_path, ms_rows = table("Measurement", 4)

    # ground truth, strictly increasing stamps
    gt_t, gt = [], []
    for lineno, (t, x, y, th) in gt_rows:
        ns = _ns(t, gt_path, lineno)
        if gt_t and ns <= gt_t[-1]:
            res.count("ground truth rows with a repeated time (dropped)")
            continue
        gt_t.append(ns)
        gt.append((float(x), float(y), wrap_angle(float(th))))
    if len(gt_t) < 2:
        raise DatasetError(f"{gt_path.name}: fewer than two ground-truth rows")
    gt_t, gt = np.array(gt_t), np.array(gt)

    # measurements grouped by time
    scans: dict[int, list[tuple[float, float, int]]] = {}
    for lineno, (t, code, r, b) in ms_rows:
        ns = _ns(t, ms_path, lineno)
        subject = barcode_to_subject.get(int(float(code)))
        if subject is None:
            res.count("measurements of an unknown barcode (misread, dropped)")
            continue
        if subject in robot_subjects:
            res.count("measurements of another robot (dropped)")
            continue
        if subject not in landmarks:
            res.count("measurements of a subject with no ground truth (dropped)")
            continue
        rr, bb = float(r), float(b)
        if rr <= 0:
            res.count("measurements with range <= 0 (dropped)")
            continue
        scans.setdefault(ns, []).append((rr, wrap_angle(bb), subject))
    if not scans:
        raise DatasetError(f"{ms_path.name}: no usable measurement row ({len(ms_rows)} rows, all dropped: "
                           f"{', '.join(f'{k} {v}' for k, v in res.counts.items()) or 'none'})")
    latency_ns = camera_latency(gt_t, gt, scans, landmarks)
    scans = {t - latency_ns: obs for t, obs in scans.items()}  # stamped when the image was taken
    scan_times = sorted(scans)

    # odometry rows -> intervals (a, b] split at scan times
    od_t, od_u = [], []
    for lineno, (t, v, w) in od_rows:
        ns = _ns(t, od_path, lineno)
        if od_t and ns <= od_t[-1]:
            res.count("odometry rows with a repeated time (dropped)")
            continue
        od_t.append(ns)
        od_u.append((float(v), float(w)))
    if len(od_t) < 2:
        raise DatasetError(f"{od_path.name}: fewer than two odometry rows")
    lag_ns = command_lag(gt_t, gt, od_t, od_u)
    od_t = [t + lag_ns for t in od_t]  # a command moves the robot lag_ns after it was logged
    bounds = sorted(set(od_t) | {t for t in scan_times if od_t[0] < t < od_t[-1]})
    intervals = []
    j = 0
    for a, b in zip(bounds[:-1], bounds[1:]):
        while j + 1 < len(od_t) and od_t[j + 1] <= a:
            j += 1
        intervals.append((a, b, od_u[j]))

    v_scale, omega_scale, curvature = odometry_scales(gt_t, gt, intervals)
    intervals = [(a, b, (v * v_scale, w * omega_scale + curvature * v)) for a, b, (v, w) in intervals]
    sensor = camera_calibration(gt_t, gt, scans, landmarks)
    scans = {t: [(*corrected_sighting(r, b, sensor), s) for r, b, s in obs] for t, obs in scans.items()}
    cal = noise_sigmas(gt_t, gt, intervals, scans, landmarks)
    cal.update(sensor, v_scale=v_scale, omega_scale=omega_scale, curvature_per_m=curvature,
               command_lag_s=lag_ns / 1e9, camera_latency_s=latency_ns / 1e9)
    res.counts.update({f"calibrated {k}": round(v, 5) for k, v in cal.items()})

    start = interpolate_poses(np.array([od_t[0]]), gt_t, gt)[0]
    res.messages.append((keys.truth_landmarks, LandmarkLayout(
        stamp_ns=int(gt_t[0]), seq=0,
        landmarks=[LandmarkPoint(id=s, x=x, y=y) for s, (x, y) in sorted(landmarks.items())])))
    for i, (t, p) in enumerate(zip(gt_t, gt)):
        res.messages.append((keys.truth_pose, Pose2D(stamp_ns=int(t), seq=i, x=float(p[0]), y=float(p[1]),
                                                      theta=float(p[2]))))
    for i, (a, b, (v, w)) in enumerate(intervals):
        res.messages.append((keys.odom, Odometry(stamp_ns=b, seq=i, v=v, omega=w, dt=(b - a) / 1e9,
                                                 v_std=cal["v_std"], omega_std=cal["omega_std"])))
    for i, t in enumerate(scan_times):
        res.messages.append((keys.scan, RangeBearingScan(
            stamp_ns=t, seq=i, observations=[
                RangeBearing(range=r, bearing=b, landmark_id=s,
                             range_std=math.hypot(cal["range_std_at_0m"], cal["range_std_per_m"] * r))
                for r, b, s in scans[t]],
            range_std=cal["range_std"], bearing_std=cal["bearing_std"])))
    res.count("odometry messages", len(intervals))
    res.count("scans", len(scan_times))
    res.count("observations", sum(len(v) for v in scans.values()))
    res.count("ground truth poses", len(gt_t))
    res.scenario_toml = _scenario_toml(f"mrclam6-robot{robot}", start, cal)
    return res


def _scenario_toml(name: str, start, cal: dict, gate_prob: float = 0.999) -> str:
    return f"""# written by zslam import: estimator settings for this dataset
name = "{name}"

[robot]
initial_pose = [{float(start[0])!r}, {float(start[1])!r}, {float(start[2])!r}]

[estimator]
v_std = {cal['v_std']!r}
omega_std = {cal['omega_std']!r}
range_std = {cal['range_std']!r}
bearing_std = {cal['bearing_std']!r}
initial_pose_std = [0.01, 0.01, 0.01]
gate_prob = {gate_prob!r}
"""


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
                    i, j = int(parts[1]), int(parts[2])
                    dx, dy, dth, cxx, _cxy, _cxt, cyy, _cyt, ctt = map(float, parts[3:])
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
                    i, lid = int(parts[1]), int(parts[2])
                    x, y, cxx, _cxy, cyy = map(float, parts[3:])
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
    out = pathlib.Path(out)
    partial = out.with_name(out.name + ".partial")
    rec = McapRecorder(partial, keys, meta, [("scenario.toml", "application/toml", res.scenario_toml.encode())])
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
    parser.add_argument("--step", type=float, default=0.1, help="victoria-park: seconds of logical time per pose")
    parser.add_argument("--odometry-noise-scale", type=float, default=3.0,
                        help="victoria-park: factor on the file's odometry sigmas (default 3)")
    parser.add_argument("--out", required=True, help="MCAP file to write")
    parser.add_argument("--ns", default="zslam", help="key namespace of the log (default: zslam)")


def run(args) -> int:
    from zslam import common

    keys = Keys(args.ns)
    progress = common.Progress(f"reading {pathlib.Path(args.path).name}", 0, " lines")
    tick = lambda n: progress.update(n)
    try:
        if args.dataset == "mrclam":
            if not 1 <= args.robot <= 5:
                raise ZslamError("--robot must be 1..5")
            res = import_mrclam(args.path, args.robot, tick, keys)
        else:
            res = import_victoria_park(args.path, args.step, tick, keys, args.odometry_noise_scale)
    finally:
        progress.close()
    write_import(res, args.out, keys, f"{args.dataset}:{args.path}", " ".join(["zslam", *sys.argv[1:]]))
    for k, v in res.counts.items():
        print(f"  {k}: {v}")
    print(f"wrote {args.out}")
    return 0
