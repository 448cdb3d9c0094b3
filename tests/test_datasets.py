"""Importers on small slices of the real datasets, and the evaluator against evo."""

import hashlib
import json
import math
import pathlib
import re
import shutil
import subprocess
import sys
import zipfile

import numpy as np
import pytest

from schemas import Keys, LandmarkLayout, Odometry, Pose2D, RangeBearingScan, decode, encode
from schemas.calibration import NOMINAL_MRCLAM, load_calibration
from schemas.scenario import parse_scenario
from slamcore.calibration import ODOMETRY_WINDOWS_S
from zslam.evaluate import Evaluation, align_se2, map_score
from zslam.importers import (
    DatasetError,
    fit_calibration,
    import_mrclam,
    import_victoria_park,
    read_mrclam,
    write_import,
)
from zslam.logread import read_log
from zslam.replay import ReplayInputs, replay_in_process

DATA = pathlib.Path(__file__).parent / "data"
ROOT = pathlib.Path(__file__).resolve().parents[1]
MRCLAM = DATA / "mrclam_slice"


def table(path):
    return [line.split() for line in open(path) if line.strip() and not line.startswith("#")]


def test_mrclam_import_counts_and_first_messages():
    res = import_mrclam(MRCLAM, 1, self_calibrate=True)
    subject_of = {int(b): int(s) for s, b in table(MRCLAM / "Barcodes.dat")}
    rows = table(MRCLAM / "Robot1_Measurement.dat")
    robots = sum(1 for r in rows if subject_of.get(int(r[1]), 0) in range(1, 6))
    assert res.counts["measurements of another robot (dropped)"] == robots == 24
    assert res.counts["observations"] == len(rows) - robots
    by_kind = {}
    for _key, msg in res.messages:
        by_kind.setdefault(type(msg), []).append(msg)
    assert len(by_kind[LandmarkLayout][0].landmarks) == 15
    assert {lm.id for lm in by_kind[LandmarkLayout][0].landmarks} == set(range(6, 21))
    odom = by_kind[Odometry]
    first = table(MRCLAM / "Robot1_Odometry.dat")[:2]
    lag_ns = round(res.counts["calibrated command_lag_s"] * 1e9)
    assert 0 <= lag_ns <= 600_000_000
    # the first command covers the interval up to the second row, shifted by the command lag
    assert odom[0].stamp_ns == 1248444187186000000 + lag_ns and odom[0].dt == pytest.approx(0.030)
    cal = {k.removeprefix("calibrated "): v for k, v in res.counts.items() if k.startswith("calibrated ")}
    v, w = float(first[0][1]), float(first[0][2])
    assert odom[0].v == pytest.approx(v * cal["v_scale"], rel=1e-3)
    assert odom[0].omega == pytest.approx(w * cal["omega_scale"] + v * cal["curvature_per_m"], rel=1e-3)
    assert all(b.stamp_ns > a.stamp_ns for a, b in zip(odom, odom[1:]))
    scans = by_kind[RangeBearingScan]
    latency_ns = round(cal["camera_latency_s"] * 1e9)
    assert 0 <= latency_ns <= 200_000_000
    # stamped when the image was taken: the logged time less the camera's latency
    assert scans[0].stamp_ns == 1248444189599000000 - latency_ns
    # the first row (barcode 14) is robot 2, dropped; barcode 90 is subject 15
    assert [o.landmark_id for o in scans[0].observations] == [15]
    # the camera's depth along its axis becomes a distance; bearing offset and scale removed
    r, b = (float(x) for x in next(row for row in rows if row[1] == "90")[2:])
    assert scans[0].observations[0].range == pytest.approx(cal["range_scale"] * r / math.cos(b), rel=1e-3)
    assert scans[0].observations[0].bearing == pytest.approx(
        b - cal["bearing_offset"] - cal["bearing_scale_error"] * b, abs=1e-4)
    assert sum(len(s.observations) for s in scans) == res.counts["observations"]
    # every scan time inside the odometry span is an odometry stamp: the scan sees odometry up to it
    odom_stamps = {o.stamp_ns for o in odom}
    assert all(s.stamp_ns in odom_stamps for s in scans if odom[0].stamp_ns < s.stamp_ns < odom[-1].stamp_ns)
    assert len(by_kind[Pose2D]) == len(table(MRCLAM / "Robot1_Groundtruth.dat"))


def test_mrclam_misreads_and_malformed_lines(tmp_path):
    d = tmp_path / "m"
    shutil.copytree(MRCLAM, d)
    with open(d / "Robot1_Measurement.dat", "a") as f:
        f.write("1248444200.000 \t  99 \t  3.0 \t 0.1 \n")
    assert import_mrclam(d, 1).counts["measurements of an unknown barcode (misread, dropped)"] == 1
    lines = open(d / "Robot1_Odometry.dat").read().splitlines()
    lines[10] = "1248444187.3 0.086 oops"
    (d / "Robot1_Odometry.dat").write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=r"Robot1_Odometry.dat:11: not a finite number: 'oops'"):
        import_mrclam(d, 1)
    lines[10] = "1248444187.3 0.086"
    (d / "Robot1_Odometry.dat").write_text("\n".join(lines) + "\n")
    with pytest.raises(DatasetError, match=r"Robot1_Odometry.dat:11: expected 3 columns, got 2"):
        import_mrclam(d, 1)


def test_victoria_park_import_and_bad_lines(tmp_path):
    res = import_victoria_park(DATA / "victoria_park_slice.txt")
    rows = table(DATA / "victoria_park_slice.txt")
    odo = [r for r in rows if r[0] == "ODOMETRY"]
    lms = [r for r in rows if r[0] == "LANDMARK"]
    assert res.counts["odometry messages"] == len(odo) and res.counts["scans"] == len(lms)
    first_scan = next(m for k, m in res.messages if isinstance(m, RangeBearingScan))
    x, y = float(lms[0][3]), float(lms[0][4])
    ob = first_scan.observations[0]
    assert ob.landmark_id == int(lms[0][2]) and ob.range == pytest.approx(np.hypot(x, y))
    assert ob.bearing == pytest.approx(np.arctan2(y, x))
    first_odom = next(m for k, m in res.messages if isinstance(m, Odometry))
    assert first_odom.v * first_odom.dt == pytest.approx(float(odo[0][3]), rel=1e-6)
    bad = tmp_path / "vp.txt"
    text = open(DATA / "victoria_park_slice.txt").read().splitlines()
    text[7] = "ODOMETRY 6 7 0.1 0.0"
    bad.write_text("\n".join(text) + "\n")
    with pytest.raises(DatasetError, match=r"vp.txt:8: ODOMETRY needs 11 fields, got 4"):
        import_victoria_park(bad)
    for line, error in [("ODOMETRY 6 seven 0.1 0 0 1e-4 0 0 4e-6 0 4e-6", r"vp.txt:8: pose 'seven' is not a whole"),
                        ("ODOMETRY 6 7 0.1 0 0 1e-4 0 0 4e-6 0 x", r"vp.txt:8: not a number: 'x'")]:
        text[7] = line
        bad.write_text("\n".join(text) + "\n")
        with pytest.raises(DatasetError, match=error):
            import_victoria_park(bad)


def test_se2_alignment_recovers_a_rigid_transform():
    rng = np.random.default_rng(0)
    src = rng.uniform(-5, 5, (50, 2))
    a = 0.7
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    R2, t2 = align_se2(src, src @ R.T + [1.0, -2.0])
    np.testing.assert_allclose(R2, R, atol=1e-12)
    np.testing.assert_allclose(t2, [1.0, -2.0], atol=1e-12)


def evo_rmse(tmp_path, ref, est, align):
    out = tmp_path / f"evo_{align}.zip"
    argv = [str(pathlib.Path(sys.executable).parent / "evo_ape"), "tum", str(ref), str(est), "--save_results", str(out),
            "--no_warnings"] + (["-a"] if align else [])
    env = {"MPLBACKEND": "Agg", "HOME": str(tmp_path), "PATH": "/usr/bin:/bin"}
    subprocess.run(argv, check=True, capture_output=True, env=env, timeout=120)
    with zipfile.ZipFile(out) as z:
        return json.loads(z.read("stats.json"))["rmse"]


@pytest.mark.slow
def test_eval_on_a_real_slice_matches_evo(tmp_path):
    pytest.importorskip("evo")
    src = tmp_path / "slice.mcap"
    res = import_mrclam(MRCLAM, 1, self_calibrate=True)
    write_import(res, src, Keys("zslam"), "slice", "test")
    replay_in_process(ReplayInputs(src), tmp_path / "est.mcap")
    rep = Evaluation(tmp_path / "est.mcap").report()
    assert rep["landmarks_true"] == 15 and rep["estimates"] > 800
    assert 0 < rep["ate_aligned_rmse_m"] <= rep["ate_rmse_m"] < 0.5
    assert rep["dead_reckoning_ate_rmse_m"] > 0
    res_cli = subprocess.run([sys.executable, "-m", "zslam", "export-tum", str(tmp_path / "est.mcap"),
                              "--out-dir", str(tmp_path / "tum")], cwd=ROOT, capture_output=True, text=True)
    assert res_cli.returncode == 0, res_cli.stderr
    ref, est = tmp_path / "tum" / "truth.tum", tmp_path / "tum" / "estimate.tum"
    assert evo_rmse(tmp_path, ref, est, align=True) == pytest.approx(rep["ate_aligned_rmse_m"], rel=1e-6)
    assert evo_rmse(tmp_path, ref, est, align=False) == pytest.approx(rep["ate_rmse_m"], rel=1e-6)
    # the same log through the CLI
    res_cli = subprocess.run([sys.executable, "-m", "zslam", "eval", str(tmp_path / "est.mcap"), "--json"],
                             cwd=ROOT, capture_output=True, text=True)
    assert json.loads(res_cli.stdout)["ate_aligned_rmse_m"] == pytest.approx(rep["ate_aligned_rmse_m"])
    assert read_log(tmp_path / "est.mcap").complete


@pytest.mark.parametrize("name, content, error", [
    ("Robot1_Groundtruth.dat", "# header only\n", r"Robot1_Groundtruth.dat: fewer than two ground-truth rows"),
    ("Landmark_Groundtruth.dat", "", r"Landmark_Groundtruth.dat: no landmark rows"),
    ("Robot1_Measurement.dat", "1248444200.000 99 3.0 0.1\n1248444201.000 98 3.0 0.1\n",
     r"Robot1_Measurement.dat: no usable measurement row \(2 rows, all dropped: measurements of an unknown "
     r"barcode \(misread, dropped\) 2\)"),
    ("Robot1_Odometry.dat", "1248444187.3 0.1 0.0\n1e30 0.1 0.0\n", r"Robot1_Odometry.dat:2: time 1e30 s out of range"),
    ("Robot1_Odometry.dat", b"1248444187.3 0.1 0.0\n\xff\xfe 0.1 0.0\n", r"Robot1_Odometry.dat:2: not text"),
    ("Barcodes.dat", "# header only\n", r"Barcodes.dat: no barcode rows"),
    ("Barcodes.dat", "1 5\n2 14\n1 41\n", r"Barcodes.dat:3: subject 1 listed again \(first on line 1\)"),
    ("Barcodes.dat", "1 5\n2 5\n", r"Barcodes.dat:2: barcode 5 is also subject 1's"),
    ("Barcodes.dat", "1 5.5\n", r"Barcodes.dat:1: barcode '5.5' is not a whole number"),
    ("Landmark_Groundtruth.dat", "6 1.0 2.0 0 0\n6 1.5 2.0 0 0\n",
     r"Landmark_Groundtruth.dat:2: subject 6 listed again \(first on line 1\)"),
    ("Robot1_Odometry.dat", "1248444187.3,0.1,0.0\n",
     r"Robot1_Odometry.dat:1: expected 3 columns, got 1 \(columns are separated by whitespace, not commas\)"),
    ("Robot1_Measurement.dat", "1248444200.000 14.5 3.0 0.1\n",
     r"Robot1_Measurement.dat:1: barcode '14.5' is not a whole number"),
])
def test_bad_mrclam_files_are_one_line_errors_naming_file_and_line(tmp_path, name, content, error):
    d = tmp_path / "m"
    shutil.copytree(MRCLAM, d)
    (d / name).write_bytes(content if isinstance(content, bytes) else content.encode())
    with pytest.raises(DatasetError, match=error):
        import_mrclam(d, 1)


def test_a_byte_order_mark_is_not_part_of_the_first_line(tmp_path):
    """A file saved by a Windows editor starts with a UTF-8 byte order mark: the import is the same."""
    d = tmp_path / "m"
    shutil.copytree(MRCLAM, d)
    before = import_mrclam(d, 1)
    for name in ("Barcodes.dat", "Landmark_Groundtruth.dat", "Robot1_Odometry.dat", "Robot1_Measurement.dat"):
        (d / name).write_bytes(b"\xef\xbb\xbf" + (MRCLAM / name).read_bytes())
    after = import_mrclam(d, 1)
    assert after.messages == before.messages and after.counts == before.counts


def test_bad_victoria_park_arguments_and_zero_covariances_are_refused_and_leave_no_log(tmp_path):
    out = tmp_path / "vp.mcap"
    for argv, error in ((["--step", "0"], "--step must be in"), (["--step", "-1"], "--step must be in"),
                        (["--odometry-noise-scale", "-1"], "--odometry-noise-scale must be > 0")):
        res = subprocess.run([sys.executable, "-m", "zslam", "import", "victoria-park",
                              str(DATA / "victoria_park_slice.txt"), "--out", str(out), *argv], cwd=ROOT,
                             capture_output=True, text=True, timeout=60)
        assert res.returncode == 2 and res.stderr.strip().startswith(f"zslam: error: {error}"), res.stderr
        assert not out.exists() and not list(tmp_path.glob("*.partial"))
    text = open(DATA / "victoria_park_slice.txt").read().splitlines()
    n = next(i for i, line in enumerate(text) if line.startswith("LANDMARK"))
    parts = text[n].split()
    parts[5] = parts[7] = "0"
    text[n] = " ".join(parts)
    bad = tmp_path / "zero.txt"
    bad.write_text("\n".join(text) + "\n")
    with pytest.raises(DatasetError, match=rf"zero.txt:{n + 1}: sighting variances must be finite and > 0"):
        import_victoria_park(bad)


def zslam(*argv, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "zslam", *map(str, argv)], cwd=cwd, capture_output=True, text=True,
                          timeout=300)


def test_calibrate_writes_a_reviewable_file_that_import_applies_exactly(tmp_path):
    cal_file = tmp_path / "robot1.toml"
    res = zslam("calibrate", "mrclam", MRCLAM, "--robot", 1, "--out", cal_file)
    assert res.returncode == 0, res.stderr
    cal = load_calibration(cal_file)
    assert cal.format == "zslam-calibration/1"
    assert cal.fitted_on.dataset == "mrclam_slice" and cal.fitted_on.robot == 1
    truth = MRCLAM / "Robot1_Groundtruth.dat"
    assert cal.fitted_on.ground_truth_sha256 == hashlib.sha256(truth.read_bytes()).hexdigest()
    r = cal.residuals
    # correcting the systematic errors shrinks the residuals it targets
    assert r["heading_std_1s_corrected"] < r["heading_std_1s_raw"]
    assert abs(r["range_median_corrected"]) < abs(r["range_median_raw"])
    # the messages' odometry sigma is the largest of those fitted over each window length, and the
    # estimator takes each window's as its short-term noise
    windows = cal.odometry.noise_windows
    assert [w for w, _, _ in windows] == list(ODOMETRY_WINDOWS_S)
    assert cal.odometry.v_std == max(v for _, v, _ in windows) and "fitted over 1s / 16s windows" in res.stdout
    imported = parse_scenario(import_mrclam(MRCLAM, 1, calibration=cal).scenario_toml).estimator
    o = cal.odometry
    assert imported.odometry_noise_windows == [(w, v / o.v_std, om / o.omega_std) for w, v, om in windows]
    assert imported.reanchor_on_repair  # re-anchored on the causal solve after each repair (README)
    # the file applied to the run it was fitted on gives the in-sample import, message for message
    applied = import_mrclam(MRCLAM, 1, calibration=cal)
    in_sample = import_mrclam(MRCLAM, 1, self_calibrate=True)
    assert [(k, encode(m)) for k, m in applied.messages] == [(k, encode(m)) for k, m in in_sample.messages]
    assert applied.calibration_source == "mrclam_slice robot 1"


def test_import_without_truth_or_calibration_starts_at_the_origin_with_nominal_values(tmp_path):
    d = tmp_path / "MRCLAM_Dataset42"
    shutil.copytree(MRCLAM, d)
    (d / "Robot1_Groundtruth.dat").unlink()
    out = tmp_path / "run.mcap"
    res = zslam("import", "mrclam", d, "--robot", 1, "--out", out)
    assert res.returncode == 0, res.stderr
    assert "calibration: nominal" in res.stdout and "no Robot1_Groundtruth.dat" in res.stdout
    assert "mrclam42-robot1" in res.stdout
    contents = read_log(out)
    topics = {t for t, *_ in contents.messages}
    assert "zslam/truth/pose" not in topics and "zslam/truth/landmarks" in topics
    scenario_text = contents.attachments["scenario.toml"].decode()
    assert 'name = "mrclam42-robot1"' in scenario_text and "initial_pose = [0.0, 0.0, 0.0]" in scenario_text
    # nominal: commands as logged, noise as documented
    odom = [decode(Odometry, data) for t, _, _, data in contents.messages if t == "zslam/odom"]
    first_row = table(MRCLAM / "Robot1_Odometry.dat")[0]
    assert odom[0].v == float(first_row[1]) and odom[0].v_std == NOMINAL_MRCLAM.odometry.v_std
    assert odom[0].stamp_ns == 1248444187186000000  # no command lag
    # calibration needs truth: a one-line error naming the missing file
    res = zslam("calibrate", "mrclam", d, "--robot", 1, "--out", tmp_path / "c.toml")
    assert res.returncode == 2 and "Robot1_Groundtruth.dat" in res.stderr and "Traceback" not in res.stderr
    assert not (tmp_path / "c.toml").exists()


@pytest.mark.parametrize("edit, error", [
    (lambda s: s.replace("[camera]", "[camera]\nfocal = 3.0"), "Object contains unknown field `focal`"),
    (lambda s: s.replace("format = \"zslam-calibration/1\"", "format = \"zslam-calibration/9\""), "format"),
    (lambda s: re.sub(r"v_scale = .*", "v_scale = -1.0", s), "v_scale"),
    (lambda s: re.sub(r"omega_std = .*", "omega_std = nan", s), "omega_std"),
    (lambda s: s[: len(s) // 2] + "\x00[[", "calibration"),
])
def test_bad_calibration_files_are_one_line_errors(tmp_path, edit, error):
    good = tmp_path / "good.toml"
    assert zslam("calibrate", "mrclam", MRCLAM, "--out", good).returncode == 0
    bad = tmp_path / "bad.toml"
    bad.write_text(edit(good.read_text()))
    res = zslam("import", "mrclam", MRCLAM, "--calibration", bad, "--out", tmp_path / "x.mcap")
    assert res.returncode == 2 and error in res.stderr and "Traceback" not in res.stderr, res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and not (tmp_path / "x.mcap").exists()


@pytest.mark.slow
def test_eval_without_pose_truth_scores_the_map_and_the_nis(tmp_path):
    d = tmp_path / "MRCLAM_Dataset7"
    shutil.copytree(MRCLAM, d)
    cal = fit_calibration(read_mrclam(MRCLAM, 1))
    (d / "Robot1_Groundtruth.dat").unlink()
    write_import(import_mrclam(d, 1, calibration=cal), tmp_path / "in.mcap", Keys("zslam"), "t", "test")
    replay_in_process(ReplayInputs(tmp_path / "in.mcap"), tmp_path / "est.mcap")
    res = zslam("eval", tmp_path / "est.mcap", "--json")
    assert res.returncode == 0, res.stderr
    rep = json.loads(res.stdout)
    assert rep["pose_truth"] is False and "ate_aligned_rmse_m" not in rep
    assert 0 < rep["map_aligned_rmse_m"] < 0.5 and rep["landmarks_mapped"] == len(rep["map_errors_m"])
    assert 0 < rep["nis_per_dof_mean"] < 3 and 0 <= rep["nis_within_95_percent"] <= 1
    assert rep["sightings_accepted"] > 0
    # the map error is the same against the dataset's own file, and moves with a moved landmark
    lm_file = d / "Landmark_Groundtruth.dat"
    same = json.loads(zslam("eval", tmp_path / "est.mcap", "--json", "--landmarks", lm_file).stdout)
    assert same["map_errors_m"] == rep["map_errors_m"]
    rows = lm_file.read_text().splitlines()
    i = next(k for k, line in enumerate(rows) if line.split() and line.split()[0] == next(iter(rep["map_errors_m"])))
    parts = rows[i].split()
    parts[1] = repr(float(parts[1]) + 3.0)
    rows[i] = " ".join(parts)
    moved = tmp_path / "moved.dat"
    moved.write_text("\n".join(rows) + "\n")
    worse = json.loads(zslam("eval", tmp_path / "est.mcap", "--json", "--landmarks", moved).stdout)
    assert worse["map_max_error_m"] > 1.0 > rep["map_max_error_m"]
    table_out = zslam("eval", tmp_path / "est.mcap")
    assert table_out.returncode == 0 and "map_error_m[" in table_out.stdout


def test_map_score_is_invariant_to_the_gauge_and_names_swapped_labels():
    rng = np.random.default_rng(3)
    truth = {i: tuple(rng.uniform(-5, 5, 2)) for i in range(6, 21)}
    a = 1.1
    R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
    noise = {i: rng.normal(0, 0.05, 2) for i in truth}
    est = {i: tuple(R @ (np.array(xy) + noise[i]) + [4.0, -7.0]) for i, xy in truth.items()}
    score = map_score(est, truth)
    expected = np.sqrt(np.mean([np.sum((n - np.mean(list(noise.values()), axis=0)) ** 2) for n in noise.values()]))
    assert score["map_aligned_rmse_m"] == pytest.approx(expected, rel=0.1)
    assert set(score["map_errors_m"]) == {str(i) for i in truth} and "map_labels_at_another_landmark" not in score
    est[11], est[17] = est[17], est[11]  # two labels exchanged
    swapped = map_score(est, truth)
    assert swapped["map_labels_at_another_landmark"] == {"11": 17, "17": 11}
    assert swapped["map_max_error_m"] > 1.0
    # the others, aligned again without the two: the noise alone, while the RMSE of all stays
    rest = {i: xy for i, xy in est.items() if i not in (11, 17)}
    others = [noise[i] for i in rest]
    expected_rest = np.sqrt(np.mean([np.sum((n - np.mean(others, axis=0)) ** 2) for n in others]))
    assert swapped["map_aligned_rmse_without_those_labels_m"] == pytest.approx(expected_rest, rel=0.1)
    assert swapped["map_aligned_rmse_m"] > 5 * swapped["map_aligned_rmse_without_those_labels_m"]
    assert "map_aligned_rmse_without_those_labels_m" not in score
    assert map_score({6: (0.0, 0.0)}, truth) == {}
