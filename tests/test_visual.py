"""Pictures: the Rerun recording read back, Foxglove channels against Foxglove's own message
definitions, and the PNG plot."""

import json
import os
import pathlib
import struct
import subprocess
import sys

import jsonschema
import pytest

from nodes.foxglove import FoxgloveChannels
from nodes.inprocess import generate_inputs, run_estimator
from nodes.mcapwriter import McapRecorder
from schemas import Keys
from tests.helpers import ROOT, small_scenario
from zslam.logread import read_log

KEYS = Keys("v")


@pytest.fixture(scope="module")
def run_log(tmp_path_factory):
    """A small simulated run with truth, written with the Foxglove channels."""
    path = tmp_path_factory.mktemp("viz") / "run.mcap"
    scenario = small_scenario()
    inputs = generate_inputs(scenario, KEYS)
    _, outputs = run_estimator(scenario, KEYS, inputs)
    rec = McapRecorder(path, KEYS, foxglove=FoxgloveChannels(KEYS))
    for k, d in sorted(inputs + outputs, key=lambda kd: json.loads(kd[1])["stamp_ns"]):
        rec.write(k, d)
    rec.finish()
    counts = {}
    for k, _ in inputs + outputs:
        counts[k] = counts.get(k, 0) + 1
    scans_with_dof = sum(1 for k, d in outputs if k == KEYS.estimate_stats and json.loads(d)["dof"] > 0)
    return path, counts, scans_with_dof


@pytest.mark.slow
def test_rerun_recording_has_the_entities_and_counts(run_log, tmp_path):
    rerun_chunk = pytest.importorskip("rerun.chunk")
    path, counts, scans_with_dof = run_log
    rrd = tmp_path / "run.rrd"
    res = subprocess.run([sys.executable, "-m", "zslam", "view", str(path), "--rrd", str(rrd)], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    reader = rerun_chunk.RrdReader(rrd)
    assert [r.recording_id for r in reader.recordings()] == ["run"] and reader.blueprints()
    rows: dict[str, int] = {}
    static: set[str] = set()
    for chunk in reader.store().stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
        if chunk.is_static:
            static.add(chunk.entity_path)
    # the robot and the plots once per estimate stamp (10 Hz here, the logger's cap)
    n_stamps = len({json.loads(d)["stamp_ns"] for d in stamps_of(path, KEYS.estimate_pose)})
    assert rows["/plots/landmarks"] == n_stamps and rows["/world/estimate/robot_ellipse"] == n_stamps
    assert rows["/plots/nees"] == n_stamps and rows["/plots/position_error"] == n_stamps
    assert rows["/plots/nis"] == scans_with_dof
    assert rows["/world/estimate/observations"] == counts[KEYS.scan]
    ellipses = rows["/world/estimate/landmark_ellipses"]
    assert rows["/world/estimate/landmarks"] == ellipses >= counts[KEYS.estimate_map] - 1
    assert "/world/truth/landmarks" in static
    assert rows["/world/estimate/trajectory"] >= 10 and rows["/world/truth/trajectory"] >= 10
    env = {**os.environ, "XDG_CONFIG_HOME": str(tmp_path), "XDG_DATA_HOME": str(tmp_path), "HOME": str(tmp_path)}
    rerun_bin = pathlib.Path(sys.executable).parent / "rerun"
    verify = subprocess.run([str(rerun_bin), "rrd", "verify", str(rrd)], capture_output=True, text=True, env=env,
                            timeout=120)
    assert verify.returncode == 0, verify.stderr


def stamps_of(path, key):
    return [d for k, _, _, d in read_log(path).messages if k == key]


FIELD_TYPES = {
    "timestamp": "Timestamp", "lifetime": "Duration", "poses": "Pose", "pose": "Pose", "position": "Vector3",
    "orientation": "Quaternion", "entities": "SceneEntity", "spheres": "SpherePrimitive", "size": "Vector3",
    "color": "Color", "lines": "LinePrimitive", "points": "Point3",
}


def build(messages, name: str, value: dict):
    """A foxglove-sdk message from our JSON: its constructors refuse unknown fields and wrong types."""
    kwargs = {}
    for field, v in value.items():
        kind = FIELD_TYPES.get(field)
        if field == "type":  # the line type enum, by its protobuf number
            enum = messages.LinePrimitiveLineType
            v = {int(e): e for e in (enum.LineStrip, enum.LineLoop, enum.LineList)}[v]
        elif kind and isinstance(v, list):
            v = [build(messages, kind, x) for x in v]
        elif kind and isinstance(v, dict):
            v = build(messages, kind, v)
        kwargs[field] = v
    return getattr(messages, name)(**kwargs)


def test_foxglove_channels_follow_foxglove_schemas(run_log):
    messages = pytest.importorskip("foxglove.messages")
    path, counts, _ = run_log
    contents = read_log(path)
    fox = {t: s for t, s in contents.channels.items() if "/foxglove/" in t}
    assert fox == {"v/foxglove/trajectory_estimate": "foxglove.PosesInFrame",
                   "v/foxglove/trajectory_truth": "foxglove.PosesInFrame",
                   "v/foxglove/map": "foxglove.SceneUpdate"}
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    schemas = {c.topic: json.loads(summary.schemas[c.schema_id].data) for c in summary.channels.values()}
    seen = 0
    for topic, _stamp, _, data in contents.messages:
        if topic not in fox:
            continue
        msg = json.loads(data)
        jsonschema.validate(msg, schemas[topic])
        built = build(messages, fox[topic].split(".")[1], msg)
        assert len(built.encode()) > 0
        if fox[topic] == "foxglove.SceneUpdate":
            assert {e["id"] for e in msg["entities"]} == {"estimated_landmarks", "true_landmarks"}
        else:
            assert msg["frame_id"] == "world" and msg["poses"]
        seen += 1
    assert seen == 3 * counts[KEYS.estimate_map]


def png_size(path):
    with open(path, "rb") as f:
        head = f.read(24)
    assert head[:8] == b"\x89PNG\r\n\x1a\n"
    return struct.unpack(">II", head[16:24])


@pytest.mark.slow
def test_plot_writes_a_png_of_the_requested_size(run_log, tmp_path):
    pytest.importorskip("matplotlib")
    path, _, _ = run_log
    out = tmp_path / "run.png"
    res = subprocess.run([sys.executable, "-m", "zslam", "plot", str(path), "--out", str(out), "--width", "1200",
                          "--height", "700"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert png_size(out) == (1200, 700)
    assert out.stat().st_size > 30_000  # a drawn figure, not an empty canvas


@pytest.mark.slow
def test_plot_draws_a_log_without_pose_truth(run_log, tmp_path):
    """A real run (Victoria Park, say) has no truth/pose: the picture shows the estimate, the map
    and the filter's own consistency instead of refusing."""
    pytest.importorskip("matplotlib")
    path, _, _ = run_log
    no_truth = tmp_path / "no_truth.mcap"
    rec = McapRecorder(no_truth, KEYS)
    for topic, _, _, data in read_log(path).messages:
        if topic not in (KEYS.truth_pose, KEYS.truth_landmarks, KEYS.truth_associations):
            rec.write(topic, data)
    rec.finish()
    out = tmp_path / "no_truth.png"
    res = subprocess.run([sys.executable, "-m", "zslam", "plot", str(no_truth), "--out", str(out), "--width", "800",
                          "--height", "500"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    assert png_size(out) == (800, 500) and out.stat().st_size > 20_000
    ev = subprocess.run([sys.executable, "-m", "zslam", "eval", str(no_truth), "--json"], cwd=ROOT,
                        capture_output=True, text=True, timeout=120)
    assert ev.returncode == 0, ev.stderr  # without any truth: the filter's own consistency, no map score
    rep = json.loads(ev.stdout)
    assert rep["pose_truth"] is False and 0 < rep["nis_per_dof_mean"] < 3 and "map_aligned_rmse_m" not in rep


def test_the_foxglove_histories_stay_bounded_however_long_the_run():
    from schemas import InputSeq, MapEstimate, PoseEstimate, encode

    fox = FoxgloveChannels(KEYS, max_poses=10)
    for i in range(5000):
        fox.on_message(KEYS.estimate_pose, encode(PoseEstimate(
            stamp_ns=i, seq=i, x=float(i), y=0.0, theta=0.0, covariance=[0.0] * 9, landmark_count=0,
            input_seq=InputSeq(odom=i, scan=-1))))
    assert len(fox.estimate) <= 20
    out = fox.on_message(KEYS.estimate_map, encode(MapEstimate(stamp_ns=5000, seq=0, landmarks=[])))
    poses = json.loads(next(d for t, _, _, d, _ in out if t == fox.topic_estimate))["poses"]
    xs = [p["position"]["x"] for p in poses]
    assert len(xs) <= 10 and xs[-1] == 4999.0 and xs == sorted(xs)
    assert xs[0] < 1000  # the whole run, evenly thinned, not only its recent part
