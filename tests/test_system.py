"""Multi-process system tests: real node processes over Zenoh on loopback, each test in its own
namespace and on its own port."""

import json
import math
import os
import pathlib
import random
import signal
import subprocess
import sys
import threading
import time
import uuid

import numpy as np
import pytest
import zenoh

from nodes.inprocess import generate_inputs, run_estimator
from nodes.mcapwriter import McapRecorder
from nodes.runtime import free_tcp_endpoint, zenoh_config
from schemas import (
    EndOfStream,
    Header,
    InputSeq,
    Keys,
    Odometry,
    Pose2D,
    PoseEstimate,
    RangeBearing,
    RangeBearingScan,
    StateSnapshot,
    decode,
    encode,
)
from schemas.scenario import parse_scenario
from tests.conftest import descendants, kill_tree, snapshot, still_running
from tests.helpers import ROOT, SMALL_SCENARIO, record_run, small_scenario, zslam_side_by_side
from zslam.diff import compare
from zslam.info import summarize
from zslam.logread import read_log
from zslam.replay import ReplayInputs, replay_in_process

pytestmark = pytest.mark.system

ZSLAM = [sys.executable, "-m", "zslam"]


_STARTED: list | None = None  # the running test's `processes` list (see conftest)


@pytest.fixture
def ns(processes):
    """A namespace of this test's own; what it starts through `launch` is stopped by PID after."""
    global _STARTED
    _STARTED = processes
    yield f"t{uuid.uuid4().hex[:10]}"
    _STARTED = None


def launch(ns, out, *extra, endpoint=None, env=None):
    endpoint = endpoint or free_tcp_endpoint()
    argv = [*ZSLAM, "launch", "--ns", ns, "--out", str(out), "--listen", endpoint, *extra]
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env=None if env is None else {**os.environ, **env})
    if _STARTED is not None:
        _STARTED.append(proc)
    return proc, endpoint


def assert_replays_identical(log, tmp_path):
    """``zslam replay`` of ``log`` over Zenoh and in-process: each exits 0 with its estimates byte for byte."""
    for extra in ([], ["--in-process"]):
        r = tmp_path / f"r{len(extra)}.mcap"
        res = subprocess.run([*ZSLAM, "replay", str(log), "--out", str(r), *extra], cwd=ROOT, capture_output=True,
                             text=True, timeout=120)
        assert res.returncode == 0, res.stderr
        assert compare(log, r) is None, extra


def start(argv, **kw):
    """A zslam command in the background, stopped by PID after the test."""
    proc = subprocess.Popen([*ZSLAM, *argv], cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, **kw)
    _STARTED.append(proc)
    return proc


def finish(proc, timeout=120):
    try:
        out, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        kill_tree(proc)
        try:
            out, err = proc.communicate(timeout=10)
        except subprocess.TimeoutExpired:  # the pipes are held by orphaned children
            out, err = "", "(output held open by orphaned node processes)"
        pytest.fail(f"launch did not finish: {err[-2000:]}")
    return proc.returncode, out, err


def counts(path):
    return {k: v["count"] for k, v in summarize(path)["channels"].items()}


def data_counts(path):
    """Message counts of the channels a run determines (inputs, truth, estimates, end markers):
    not the diagnostics (paced by the wall clock) or the Foxglove trajectories (drawn at each map
    from what the recorder has seen so far, which depends on arrival order across keys)."""
    return {k: n for k, n in counts(path).items() if "/foxglove/" not in k and "/diag/" not in k}


def wait_for(predicate, timeout, what):
    deadline = time.monotonic() + timeout
    while not predicate():
        if time.monotonic() > deadline:
            pytest.fail(f"timed out waiting for {what}")
        time.sleep(0.05)


def test_launch_records_every_channel_and_an_outside_client_decodes_estimates(ns, tmp_path):
    out = tmp_path / "run.mcap"
    proc, endpoint = launch(ns, out, "--rate", "2", "--duration", "12")
    sub = subprocess.run([sys.executable, str(ROOT / "examples" / "subscribe_estimate.py"), endpoint, ns, "5"],
                         capture_output=True, text=True, timeout=60)
    with zenoh.open(zenoh_config("client", [endpoint], ())) as session:
        replies = list(session.get(Keys(ns).estimate_state, timeout=10.0))
    # the same through zslam's own commands, keys relative to --ns
    got = subprocess.run([*ZSLAM, "get", "--connect", endpoint, "--ns", ns], capture_output=True, text=True,
                         timeout=60)
    echoed = subprocess.run([*ZSLAM, "echo", "estimate/pose", "--connect", endpoint, "--ns", ns, "--count", "3"],
                            capture_output=True, text=True, timeout=60)
    rc, stdout, stderr = finish(proc)
    assert got.returncode == 0, got.stderr
    (line,) = got.stdout.splitlines()
    got_state = json.loads(line)
    assert got_state["key"] == f"{ns}/estimate/state" and len(got_state["message"]["mean"]) >= 3
    assert echoed.returncode == 0, echoed.stderr
    assert [json.loads(e)["key"] for e in echoed.stdout.splitlines()] == [f"{ns}/estimate/pose"] * 3
    assert len(replies) == 1 and replies[0].ok is not None, replies
    state = decode(StateSnapshot, replies[0].ok.payload.to_bytes())
    n = 3 + 2 * len(state.landmark_ids)
    assert len(state.mean) == n and len(state.covariance) == n * n and state.landmark_ids
    cov = np.array(state.covariance).reshape(n, n)
    assert np.all(np.linalg.eigvalsh(cov) > 0)
    assert rc == 0, stderr
    # the snapshot is the state of one moment: the pose published for an input of that stamp
    at_stamp = [decode(PoseEstimate, d) for k, _, _, d in read_log(out).messages
                if k == Keys(ns).estimate_pose and decode(PoseEstimate, d).stamp_ns == state.stamp_ns]
    assert any([e.x, e.y, e.theta] == state.mean[:3] and np.allclose(np.reshape(e.covariance, (3, 3)), cov[:3, :3],
                                                                        rtol=1e-12, atol=0)
               for e in at_stamp), (state.mean[:3], [(e.x, e.y, e.theta) for e in at_stamp])
    lines = sub.stdout.splitlines()
    assert len(lines) == 5 and all(line.startswith("t=") and " x=" in line for line in lines), sub.stderr
    c = counts(out)
    k = Keys(ns)
    assert c[k.odom] == 120 and c[k.truth_pose] == 121 and c[k.scan] == 121
    assert c[k.estimate_pose] == 241 and c[k.estimate_stats] == 121 and c[k.truth_landmarks] == 1
    assert c[k.estimate_map] >= 12 and c[k.eos("estimator")] == 3
    assert "final pose error" in stdout and "landmarks mapped" in stdout
    assert summarize(out)["metadata"]["zslam"]["seed"] == "7"


def test_same_scenario_twice_gives_identical_logs_and_replays(ns, tmp_path):
    a, b = tmp_path / "a.mcap", tmp_path / "b.mcap"
    for path in (a, b):
        rc, _, err = finish(launch(ns, path, "--rate", "0", "--duration", "25")[0])
        assert rc == 0, err
    assert compare(a, b) is None
    ins = lambda p: sorted((k, s, d) for k, _, s, d in read_log(p).messages if k.endswith(("/odom", "/scan")))  # noqa: E731
    assert ins(a) == ins(b) and len(ins(a)) == 501
    for extra in ([], ["--in-process"], ["--jitter-window", "25"]):
        r = tmp_path / f"r{len(extra)}.mcap"
        res = subprocess.run([*ZSLAM, "replay", str(a), "--out", str(r), *extra], cwd=ROOT, capture_output=True,
                             text=True, timeout=120)
        assert res.returncode == 0, res.stderr
        diff = subprocess.run([*ZSLAM, "diff", str(a), str(r)], cwd=ROOT, capture_output=True, text=True)
        assert (diff.returncode, diff.stdout.strip()) == (0, "identical"), extra


def test_sightings_the_estimator_refuses_live_are_counted_drops_and_the_run_completes_and_replays(ns, tmp_path):
    """The sensor's own scans with a sighting past limits.max_range, refused as implausible: the
    scan stream goes on at once (not held behind each refused seq until its end), launch exits 0
    with every refused seq counted as a drop, and a replay refuses the same ones."""
    scenario = tmp_path / "limited.toml"
    scenario.write_text(SMALL_SCENARIO + "[estimator.limits]\nmax_range = 5.5\n")
    out = tmp_path / "run.mcap"
    rc, stdout, err = finish(launch(ns, out, str(scenario), "--rate", "0", "--duration", "12")[0])
    assert rc == 0 and "complete: every stream gap-free, every input accounted for" in stdout, err
    diags = [json.loads(d) for k, _, _, d in read_log(out).messages if k == f"{ns}/diag/estimator"]
    final = next(d for d in diags if d["final"])
    refused = final["drops"][f"{ns}/scan: implausible input"]
    scan = final["inputs"]["scan"]
    assert refused > 0 and scan["dropped"] == refused and scan["missing"] == 0
    assert scan["consumed"] + scan["dropped"] == scan["last_seq"] + 1
    assert_replays_identical(out, tmp_path)


def test_diff_names_the_first_difference(tmp_path):
    keys = Keys("d")
    for name, x in (("a", 1.0), ("b", 1.5)):
        rec = McapRecorder(tmp_path / f"{name}.mcap", keys)
        for seq in range(3):
            est = PoseEstimate(stamp_ns=seq, seq=seq, x=x if seq == 2 else 0.0, y=0.0, theta=0.0,
                               covariance=[0.0] * 9, landmark_count=0,
                               input_seq=InputSeq(odom=seq, scan=-1))
            rec.write(keys.estimate_pose, encode(est))
        rec.finish()
    res = subprocess.run([*ZSLAM, "diff", str(tmp_path / "a.mcap"), str(tmp_path / "b.mcap")], cwd=ROOT,
                         capture_output=True, text=True)
    assert res.returncode == 1
    assert res.stdout.strip() == "estimate/pose, message 2, stamp_ns 2: field $.x: 1.0 != 1.5"


def test_garbage_on_the_bus_is_dropped_and_estimates_equal_a_replay_of_the_valid_inputs(ns, tmp_path):
    out = tmp_path / "run.mcap"
    proc, endpoint = launch(ns, out, "--rate", "1", "--duration", "8")
    keys = Keys(ns)
    stop = threading.Event()
    sent = {"n": 0}

    def inject():
        conf = zenoh_config("client", [endpoint], ())
        conf.insert_json5("connect/timeout_ms", "-1")
        with zenoh.open(conf) as s:
            copies = []
            sub = s.declare_subscriber(keys.odom, lambda sample: copies.append(sample.payload.to_bytes()))
            pubs = {k: s.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK)
                    for k in (keys.odom, keys.scan)}
            bad = [b"\x00\xff not json", b'{"wrong": "schema"}',
                   b'{"stamp_ns": 1, "seq": 0, "v": NaN, "omega": 0, "dt": 0.1}',
                   b'{"stamp_ns": 1, "seq": 0, "v": null, "omega": 0, "dt": 0.1}',
                   b'{"stamp_ns": 1, "seq": 0, "observations": [{"range": -1, "bearing": 0}]}']
            while not stop.is_set():
                for i, payload in enumerate(bad):
                    pubs[keys.odom if i % 2 else keys.scan].put(payload)
                if copies:
                    pubs[keys.odom].put(copies[-1])  # a duplicate of a real message
                sent["n"] += 1
                time.sleep(0.05)
            sub.undeclare()

    t = threading.Thread(target=inject)
    t.start()
    try:
        rc, stdout, stderr = finish(proc)
    finally:
        stop.set()
        t.join(10)
    assert rc == 0, stderr
    assert sent["n"] > 20
    contents = read_log(out)
    diags = [json.loads(d) for k, _, _, d in contents.messages if k == keys.diag("estimator")]
    drops = diags[-1]["drops"]
    assert sum(drops.values()) > 50 and any("duplicate" in c for c in drops) and any("malformed" in c for c in drops)
    assert counts(out)[keys.estimate_pose] == 161  # every valid input was consumed
    replay_in_process(ReplayInputs(out), tmp_path / "replay.mcap")
    assert compare(out, tmp_path / "replay.mcap") is None
    truth = {p.stamp_ns: p for p in (decode(Pose2D, d) for k, _, _, d in contents.messages if k == keys.truth_pose)}
    est = [decode(PoseEstimate, d) for k, _, _, d in contents.messages if k == keys.estimate_pose][-1]
    assert math.hypot(est.x - truth[est.stamp_ns].x, est.y - truth[est.stamp_ns].y) < 0.5


def _pid_of(parent, node):
    """The PID of the process below ``parent`` running ``zslam node NODE``."""
    for pid in descendants(parent.pid):
        try:
            argv = pathlib.Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
        except OSError:
            continue
        if b"node" in argv and argv[argv.index(b"node") + 1:argv.index(b"node") + 2] == [node.encode()]:
            return pid
    return None


@pytest.mark.parametrize("victim", ["estimator", "recorder"])
def test_a_killed_node_is_named_and_the_log_stays_readable(ns, tmp_path, victim):
    """Without restarts (an estimator is restarted by default: the next test), a killed node ends
    the run, named."""
    out = tmp_path / "run.mcap"
    proc, _ = launch(ns, out, "--rate", "1", "--duration", "60", "--estimator-restarts", "0")
    def logged_odom():
        return summarize(out)["channels"].get(f"{ns}/odom", {}).get("count", 0)

    wait_for(lambda: proc.poll() is not None or (out.exists() and out.stat().st_size > 20_000 and logged_odom() > 5),
             60, "log data")
    pid = _pid_of(proc, victim)
    assert pid, "node process not found"
    os.kill(pid, signal.SIGKILL)
    rc, _, stderr = finish(proc, timeout=90)
    assert rc != 0
    assert f"node {victim} died" in stderr.splitlines()[-1]
    info = summarize(out)
    assert info["channels"][f"{ns}/odom"]["count"] > 5
    if victim == "recorder":
        assert info["complete"] is False
        res = subprocess.run([*ZSLAM, "info", str(out)], cwd=ROOT, capture_output=True, text=True)
        assert res.returncode == 0 and "cut short" in res.stdout
        res = subprocess.run([*ZSLAM, "replay", str(out), "--in-process", "--out", str(tmp_path / "r.mcap")],
                             cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert res.returncode == 0, res.stderr
        assert counts(tmp_path / "r.mcap")[f"{ns}/odom"] == info["channels"][f"{ns}/odom"]["count"]
    else:
        assert info["complete"] is True  # the recorder finished its file after the others stopped


def _log_of(tmp_path, keys, duration, name="big.mcap", drop=lambda k, d: False):
    """A log of the small scenario's inputs and estimates (made in-process), minus ``drop``ped inputs."""
    scenario = small_scenario(duration=duration)
    inputs = [(k, d) for k, d in generate_inputs(scenario, keys) if k in (keys.odom, keys.scan) or "/eos/" in k]
    _, outputs = run_estimator(scenario, keys, inputs)
    rec = McapRecorder(tmp_path / name, keys)
    for k, d in inputs + outputs:
        if not drop(k, d):
            rec.write(k, d)
    rec.finish()
    return tmp_path / name, sum(k in (keys.odom, keys.scan) for k, _ in inputs)


def _replay(src, out, *extra, timeout=600):
    return subprocess.run([*ZSLAM, "replay", str(src), "--out", str(out), *extra], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)


def test_replay_over_zenoh_at_full_speed_of_10k_inputs_loses_nothing(ns, tmp_path):
    keys = Keys(ns)
    src, n = _log_of(tmp_path, keys, 500.0)
    assert n >= 10_000
    res = _replay(src, tmp_path / "r.mcap", "--rate", "0")
    assert res.returncode == 0, res.stderr
    c = counts(tmp_path / "r.mcap")
    assert c[keys.odom] + c[keys.scan] == n and c[keys.estimate_pose] == n
    assert compare(src, tmp_path / "r.mcap") is None


def test_replay_over_zenoh_under_cpu_load_is_identical_every_time(ns, tmp_path, cpu_load):
    keys = Keys(ns)
    src, n = _log_of(tmp_path, keys, 500.0)
    for i in range(3):
        out = tmp_path / f"r{i}.mcap"
        res = _replay(src, out)
        assert res.returncode == 0, res.stderr
        assert compare(src, out) is None, f"replay {i} differs"
    assert all(p.poll() is None for p in cpu_load)  # the load lasted the whole test


def test_a_slowed_estimator_makes_replay_slower_not_different(ns, tmp_path):
    src, n = _log_of(tmp_path, Keys(ns), 60.0)
    res = _replay(src, tmp_path / "slow.mcap", "--estimator-slow-ms", "3")
    assert res.returncode == 0, res.stderr
    assert compare(src, tmp_path / "slow.mcap") is None


@pytest.mark.parametrize("path", ["zenoh", "in-process"])
def test_a_seq_missing_from_the_log_makes_replay_exit_nonzero_naming_it(ns, tmp_path, path):
    keys = Keys(ns)
    hole = lambda k, d: k == keys.odom and json.loads(d)["seq"] == 40  # noqa: E731
    src, _ = _log_of(tmp_path, keys, 12.0, drop=hole)
    res = _replay(src, tmp_path / "r.mcap", *(["--in-process"] if path == "in-process" else []))
    assert res.returncode != 0
    last = res.stderr.strip().splitlines()[-1]
    assert "replay incomplete" in last and "odom: 1 input seq(s) never arrived: 40" in last, res.stderr
    assert "the log lacks 1 seq(s)" in res.stderr  # said up front too


def test_an_estimator_paused_longer_than_the_stall_timeout_changes_nothing(ns, tmp_path):
    keys = Keys(ns)
    src, n = _log_of(tmp_path, keys, 60.0)
    out = tmp_path / "r.mcap"
    proc = start(["replay", str(src), "--out", str(out), "--rate", "4"])  # about 15 s
    wait_for(lambda: _pid_of(proc, "estimator") is not None and out.exists() and out.stat().st_size > 0, 60,
             "the estimator")
    pid = _pid_of(proc, "estimator")  # the paced stream takes about 15 s: the pause falls inside it
    os.kill(pid, signal.SIGSTOP)
    time.sleep(small_scenario().estimator.stall_timeout + 2.0)  # the pause itself is what is tested
    os.kill(pid, signal.SIGCONT)
    stdout, stderr = proc.communicate(timeout=300)
    if proc.returncode == 0:
        assert compare(src, out) is None
    else:  # a loud failure is allowed, a different log with exit 0 is not
        assert stderr.strip().splitlines()[-1].startswith("zslam: error:"), stderr
    assert proc.returncode == 0, stderr  # and with flow control, it is in fact complete


def _flat_out_pipeline(ns, out, logged: int, env=None):
    """A 3000 s launch at full speed, once its nodes run and ``logged`` bytes are in its log:
    (the launcher, its nodes by PID and start time)."""
    proc, _ = launch(ns, out, "--rate", "0", "--duration", "3000", env=env)
    wait_for(lambda: proc.poll() is not None or len(descendants(proc.pid)) >= 4 and out.exists()
             and out.stat().st_size > logged, 120, "a running pipeline")
    nodes = snapshot(proc)
    assert len(nodes) >= 4
    return proc, nodes


def test_ctrl_c_stops_every_node_of_a_flat_out_run(ns, tmp_path):
    out = tmp_path / "run.mcap"
    proc, nodes = _flat_out_pipeline(ns, out, logged=200_000)
    proc.send_signal(signal.SIGINT)
    rc, stdout, stderr = finish(proc, timeout=120)
    assert rc == 130, stderr
    assert still_running(nodes) == []
    assert summarize(out)["complete"] is True  # the recorder finished its file


def test_ctrl_c_stops_a_replay_over_zenoh_and_its_estimator_and_finishes_the_output(ns, tmp_path):
    """The estimator cannot finish without the replay's end of stream, so on Ctrl-C the replay
    stops it at once (it used to wait 5 s for it first)."""
    log, out = tmp_path / "run.mcap", tmp_path / "replayed.mcap"
    record_run(log, small_scenario(), Keys(ns), {"scenario_toml": SMALL_SCENARIO})
    proc = subprocess.Popen([*ZSLAM, "replay", str(log), "--rate", "0.5", "--out", str(out)], cwd=ROOT,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    wait_for(lambda: proc.poll() is not None or descendants(proc.pid) and out.exists(), 120, "a running replay")
    nodes = snapshot(proc)
    assert nodes, "the estimator runs"
    time.sleep(1.0)  # inputs on their way
    proc.send_signal(signal.SIGINT)
    rc, _, stderr = finish(proc, timeout=60)
    assert rc == 130, stderr
    assert still_running(nodes) == []
    assert summarize(out)["complete"] is True  # a finished file of what came before the stop


def test_cli_errors_are_one_line_with_nonzero_exit(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[sensor]\nmaxrange = 3\n")
    truth_only = tmp_path / "truth.mcap"
    rec = McapRecorder(truth_only, Keys("t"))
    rec.write("t/truth/pose", encode(Pose2D(stamp_ns=0, seq=0, x=0.0, y=0.0, theta=0.0)))
    rec.finish()
    cases = ((["launch", str(bad)], "unknown field `maxrange`"),
             (["smooth", str(bad)], "not a readable MCAP"),
             (["smooth", str(truth_only)], "no odom or scan channel"),
             (["info", str(tmp_path / "none.mcap")], "no such log"),
             (["replay", str(bad)], "not a readable MCAP"),
             (["schema", "Nope"], "unknown message type"),
             (["node", "estimator", "--checkpoint-dir-owner", "1"],
              "--checkpoint-dir-owner needs --checkpoint-dir"),
             (["-v", "plot", str(truth_only), "--out", str(tmp_path / "p.png"), "--width", "0"],
              "--width must be a positive number"),
             (["diff", str(tmp_path / "none.mcap"), str(truth_only)], "no such log"))
    for (argv, text), res in zip(cases, zslam_side_by_side((argv for argv, _ in cases), timeout=60)):
        assert res.returncode == 2, (argv, res.stderr)  # trouble, as cmp has it: not "different" (1)
        last = res.stderr.strip().splitlines()[-1]
        assert last.startswith("zslam: error: ") and text in last, res.stderr
        if "-v" not in argv:
            assert res.stderr.strip().count("\n") == 0, res.stderr


def test_a_node_with_no_router_and_a_launch_on_a_busy_port_say_what_to_do(ns):
    nobody = free_tcp_endpoint()
    res = subprocess.run([*ZSLAM, "node", "sensor", "--ns", ns, "--connect", nobody], cwd=ROOT, capture_output=True,
                         text=True, timeout=60)
    assert res.returncode == 2
    assert res.stderr.strip() == (f"zslam: error: cannot connect to {nobody}: nothing answers there; start "
                                  "`zslam launch` (or a Zenoh router) first, or point --connect at one")
    busy = free_tcp_endpoint()
    with zenoh.open(zenoh_config("router", (), [busy])):
        res = subprocess.run([*ZSLAM, "launch", "--ns", ns, "--listen", busy, "--duration", "1"], cwd=ROOT,
                             capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    last = res.stderr.strip().splitlines()[-1]
    assert last.startswith(f"zslam: error: cannot listen on {busy}: the address is in use") and "--listen" in last


def test_jcbb_with_clutter_replays_byte_identical(ns, tmp_path):
    out = tmp_path / "clutter.mcap"
    rc, _, err = finish(launch(ns, out, "clutter", "--rate", "0", "--duration", "20")[0])
    assert rc == 0, err
    stats = [json.loads(d) for k, _, _, d in read_log(out).messages if k.endswith("/estimate/stats")]
    assert any(None in s["associations"] for s in stats) or any(s["new_landmarks"] for s in stats)
    assert_replays_identical(out, tmp_path)


def test_launch_view_streams_live_to_a_rerun_file(ns, tmp_path):
    pytest.importorskip("rerun")
    out, rrd = tmp_path / "run.mcap", tmp_path / "live.rrd"
    rc, _, err = finish(launch(ns, out, "--rate", "0", "--duration", "10", "--view", "--rrd", str(rrd))[0])
    assert rc == 0, err
    from rerun.chunk import RrdReader

    rows = {}
    for chunk in RrdReader(rrd).store().stream():
        rows[chunk.entity_path] = rows.get(chunk.entity_path, 0) + chunk.num_rows
    stamps = {json.loads(d)["stamp_ns"] for k, _, _, d in read_log(out).messages if k == f"{ns}/estimate/pose"}
    assert rows["/plots/landmarks"] == len(stamps)
    assert "/world/estimate/landmark_ellipses" in rows and "/world/truth/trajectory" in rows


def test_fastslam2_replays_identically_in_process_and_over_zenoh_and_eval_compares_it_with_the_ekf(ns, tmp_path):
    """``zslam replay LOG --method fastslam2``: the same bytes in-process and over Zenoh; the
    override is stored in the new log, so replaying that log again runs FastSLAM again; ``zslam
    eval`` scores both logs side by side."""
    src = tmp_path / "ekf.mcap"
    record_run(src, small_scenario(duration=30.0), Keys(ns), {"scenario_toml": SMALL_SCENARIO})
    method = ("--method", "fastslam2", "--particles", "30")
    for out, extra in (("fs.mcap", ("--in-process",)), ("fs_zenoh.mcap", ())):
        res = _replay(src, tmp_path / out, *method, *extra)
        assert res.returncode == 0, res.stderr
    assert compare(tmp_path / "fs.mcap", tmp_path / "fs_zenoh.mcap") is None
    assert compare(src, tmp_path / "fs.mcap") is not None  # a different estimator, different estimates
    res = _replay(tmp_path / "fs.mcap", tmp_path / "again.mcap", "--in-process")
    assert res.returncode == 0, res.stderr
    assert compare(tmp_path / "fs.mcap", tmp_path / "again.mcap") is None
    res = subprocess.run([*ZSLAM, "eval", str(src), str(tmp_path / "fs.mcap"), "--json"], cwd=ROOT,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    reports = [json.loads(line) for line in res.stdout.splitlines()]
    assert [r["estimator"] for r in reports] == ["fej", "fastslam2 (30 particles)"]
    assert all(r["ate_aligned_rmse_m"] < 0.3 for r in reports)


LOST_SCENARIO = """
name = "lost"
seed = 1
duration = 60.0
rate_hz = 10.0
[world.random]
count = 25
area = [-6.0, -6.0, 6.0, 6.0]
min_separation = 1.5
[robot]
initial_pose = [0.0, -4.0, 0.0]
commands = [{ duration = 1000.0, v = 1.0, omega = 0.25 }]
[odometry]
v_std = 0.05
omega_std = 0.25
declare_noise = false
[estimator]
omega_std = 0.01
"""


def test_a_run_the_estimator_keeps_relocalising_replays_byte_identical_in_process_and_over_zenoh(ns, tmp_path):
    """The odometry's turn noise is 25 times what the estimator believes, so the robot is lost
    and relocalised again and again: the fixes, the waits and the re-maps give the same bytes in
    every path (tests/test_relocalise.py checks the BLAS-thread side on a larger window)."""
    scenario = parse_scenario(LOST_SCENARIO)
    src = tmp_path / "lost.mcap"
    record_run(src, scenario, Keys(ns), {"scenario_toml": LOST_SCENARIO})
    logic, _ = run_estimator(scenario, Keys(ns), generate_inputs(scenario, Keys(ns)))
    assert logic.relocalised >= 5
    for out, extra in (("in.mcap", ("--in-process",)), ("zenoh.mcap", ())):
        res = _replay(src, tmp_path / out, *extra)
        assert res.returncode == 0, res.stderr
    assert compare(tmp_path / "in.mcap", tmp_path / "zenoh.mcap") is None
    assert compare(src, tmp_path / "in.mcap") is None  # and equal to the recorded estimates


def test_a_lost_robot_re_anchored_on_the_causal_solve_replays_byte_identical_in_process_and_over_zenoh(ns, tmp_path):
    """``zslam replay LOG --reanchor-on-repair``: the filter takes the causal solve after each
    repair; in-process and over Zenoh the same bytes, other estimates than the log's, and the
    setting is stored in the new log, so replaying that log again gives its bytes again, and
    ``--no-reanchor-on-repair`` on it gives the first log's."""
    src = tmp_path / "lost.mcap"
    record_run(src, parse_scenario(LOST_SCENARIO), Keys(ns), {"scenario_toml": LOST_SCENARIO})
    for out, extra in (("in.mcap", ("--in-process",)), ("zenoh.mcap", ())):
        res = _replay(src, tmp_path / out, "--reanchor-on-repair", *extra)
        assert res.returncode == 0, res.stderr
        assert "re-anchored on the causal solve" in res.stderr
    assert compare(tmp_path / "in.mcap", tmp_path / "zenoh.mcap") is None
    assert compare(src, tmp_path / "in.mcap") is not None
    diag = [json.loads(d) for k, _, _, d in read_log(tmp_path / "zenoh.mcap").messages
            if k == f"{ns}/diag/estimator"]
    assert diag[-1]["final"] and diag[-1]["reanchored"] > 0
    res = _replay(tmp_path / "in.mcap", tmp_path / "again.mcap", "--in-process")
    assert res.returncode == 0, res.stderr
    assert compare(tmp_path / "in.mcap", tmp_path / "again.mcap") is None
    res = _replay(tmp_path / "in.mcap", tmp_path / "off.mcap", "--in-process", "--no-reanchor-on-repair")
    assert res.returncode == 0, res.stderr
    assert compare(src, tmp_path / "off.mcap") is None


def test_a_killed_launcher_leaves_no_node_running_no_checkpoints_and_the_log_readable(ns, tmp_path):
    """SIGKILL gives the launcher no chance to stop its nodes: they notice its death themselves
    (PR_SET_PDEATHSIG), stop in order, and the recorder finishes its file; the estimator removes
    the checkpoint directory the launcher made for its restarts."""
    out, tmp = tmp_path / "run.mcap", tmp_path / "tmp"
    tmp.mkdir()
    proc, nodes = _flat_out_pipeline(ns, out, logged=100_000, env={"TMPDIR": str(tmp)})
    assert len(list(tmp.glob("zslam-checkpoints-*"))) == 1
    proc.kill()
    proc.wait()
    wait_for(lambda: still_running(nodes) == [], 60, "the orphaned nodes to stop")
    assert summarize(out)["complete"] is True
    assert list(tmp.glob("zslam-checkpoints-*")) == []


def test_user_password_authentication_keeps_out_a_client_without_credentials_and_no_secret_is_logged(ns, tmp_path):
    """The whole pipeline under Zenoh's user/password authentication (one config for the
    launcher's router and every node): a client without the password cannot connect, one with
    it gets estimates; neither the password nor an environment variable reaches the log."""
    (tmp_path / "users.txt").write_text("zslam:pw-4f2a9c\n")
    config = tmp_path / "auth.json5"
    config.write_text(json.dumps({"scouting": {"multicast": {"enabled": False}},
                                  "transport": {"auth": {"usrpwd": {"user": "zslam", "password": "pw-4f2a9c",
                                                                    "dictionary_file": str(tmp_path / "users.txt")}}}}))
    out = tmp_path / "run.mcap"
    endpoint = free_tcp_endpoint()
    argv = [*ZSLAM, "launch", "--ns", ns, "--out", str(out), "--listen", endpoint, "--zenoh-config", str(config),
            "--rate", "0", "--duration", "3000"]
    proc = subprocess.Popen(argv, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "ZSLAM_TEST_SECRET": "env-7d1e"})
    _STARTED.append(proc)
    wait_for(lambda: proc.poll() is not None or out.exists() and out.stat().st_size > 50_000, 120, "a running pipeline")

    def client(credentials: bool) -> zenoh.Session:
        conf = zenoh_config("client", [endpoint], connect_timeout_ms=3000)
        if credentials:
            conf.insert_json5("transport/auth/usrpwd", json.dumps({"user": "zslam", "password": "pw-4f2a9c"}))
        return zenoh.open(conf)

    with pytest.raises(zenoh.ZError):
        client(False).close()
    session = client(True)
    try:
        got = threading.Event()
        sub = session.declare_subscriber(f"{ns}/estimate/pose", lambda s: got.set())
        assert got.wait(30), "an authenticated client receives estimates"
        sub.undeclare()
    finally:
        session.close()
    proc.send_signal(signal.SIGINT)
    rc, _, stderr = finish(proc)
    assert rc == 130, stderr
    contents = read_log(out)
    blob = json.dumps(contents.metadata) + repr([d for *_, d in contents.messages]) + repr(contents.attachments)
    assert contents.messages and "pw-4f2a9c" not in blob and "env-7d1e" not in blob


def test_mutual_tls_carries_the_pipeline_and_refuses_plain_tcp_and_strangers(ns, tmp_path):
    """`zslam certs` as the README runs it: a router on a TLS endpoint carries a whole launch;
    a plain-tcp client on the same port, a TLS client without a certificate and one whose
    certificate another CA signed are all refused."""
    certs, other = tmp_path / "certs", tmp_path / "other"
    for d in (certs, other):
        res = subprocess.run([*ZSLAM, "certs", "--out", str(d)], cwd=ROOT, capture_output=True, text=True, timeout=60)
        assert res.returncode == 0, res.stderr
    config = str(certs / "zenoh-tls.json5")
    port = free_tcp_endpoint().rsplit(":", 1)[1]
    endpoint = f"tls/localhost:{port}"
    router = start(["router", "--listen", endpoint, "--zenoh-config", config])
    assert router.stdout.readline().startswith("router ")
    out = tmp_path / "run.mcap"
    proc = start(["launch", "--ns", ns, "--out", str(out), "--connect", endpoint, "--zenoh-config", config,
                  "--rate", "0", "--duration", "20"])
    rc, stdout, stderr = finish(proc)
    assert rc == 0 and "complete: every stream" in stdout, stderr

    def refused(conf) -> bool:
        try:
            zenoh.open(conf).close()
        except zenoh.ZError:
            return True
        return False

    assert refused(zenoh_config("client", [f"tcp/127.0.0.1:{port}"], connect_timeout_ms=2000))
    no_cert = zenoh_config("client", [endpoint], connect_timeout_ms=2000)
    no_cert.insert_json5("transport/link/tls/root_ca_certificate", json.dumps(str(certs / "ca.pem")))
    assert refused(no_cert)
    assert refused(zenoh_config("client", [endpoint], (), str(other / "zenoh-tls.json5"), connect_timeout_ms=2000))
    assert not refused(zenoh_config("client", [endpoint], (), config, connect_timeout_ms=5000))
    router.send_signal(signal.SIGINT)
    assert router.wait(timeout=30) == 0


def test_access_control_gives_each_node_its_rights_and_forged_inputs_change_nothing(ns, tmp_path):
    """`zslam acl` configs on a standalone router: the launch completes; an outside viewer gets
    estimates and the state but its forged odometry, and a sim identity's forged estimates, never
    reach anyone (the log equals a clean run's); a client without credentials cannot connect."""
    acl = tmp_path / "acl"
    res = subprocess.run([*ZSLAM, "acl", "--out", str(acl), "--ns", ns], cwd=ROOT, capture_output=True, text=True,
                         timeout=60)
    assert res.returncode == 0, res.stderr
    endpoint = free_tcp_endpoint()
    router = start(["router", "--listen", endpoint, "--zenoh-config", str(acl)])
    assert router.stdout.readline().startswith("router ")
    run = lambda out: finish(start(["launch", "--ns", ns, "--out", str(out), "--connect", endpoint, "--zenoh-config",
                                    str(acl), "--rate", "0", "--duration", "20"]))
    clean = tmp_path / "clean.mcap"
    rc, stdout, stderr = run(clean)
    assert rc == 0 and "complete: every stream" in stdout, stderr

    def session(who: str | None) -> zenoh.Session:
        config = str(acl / f"{who}.json5") if who else None
        return zenoh.open(zenoh_config("client", [endpoint], (), config, connect_timeout_ms=3000))

    with pytest.raises(zenoh.ZError):
        session(None).close()
    # separate sessions: Zenoh hands a session's own puts to its own subscribers, past any router
    viewer, forger_viewer, sim = session("client"), session("client"), session("sim")
    estimates, odom_seen, stop = [], [], threading.Event()
    subs = [viewer.declare_subscriber(f"{ns}/estimate/pose", lambda s: estimates.append(1)),
            viewer.declare_subscriber(f"{ns}/odom", lambda s: odom_seen.append(1))]

    def forge():
        k = 0
        while not stop.is_set():
            forger_viewer.put(f"{ns}/odom", encode(Odometry(stamp_ns=k, seq=k, v=5.0, omega=1.0, dt=0.1)))
            sim.put(f"{ns}/estimate/pose", b'{"forged": true}')
            k += 1
            time.sleep(0.002)

    forger = threading.Thread(target=forge)
    forger.start()
    try:
        attacked = tmp_path / "attacked.mcap"
        rc, stdout, stderr = run(attacked)
    finally:
        stop.set()
        forger.join()
        for sub in subs:
            sub.undeclare()
        for s_ in (viewer, forger_viewer, sim):
            s_.close()
    assert rc == 0 and "complete: every stream" in stdout, stderr
    assert estimates and not odom_seen  # it may watch the estimate, not the inputs
    assert compare(clean, attacked) is None
    assert data_counts(clean) == data_counts(attacked)
    router.send_signal(signal.SIGINT)
    assert router.wait(timeout=30) == 0
    # the same directory with the launcher's embedded router
    embedded = tmp_path / "embedded.mcap"
    rc, stdout, stderr = finish(launch(ns, embedded, "--zenoh-config", str(acl), "--rate", "0", "--duration", "20")[0])
    assert rc == 0 and "complete: every stream" in stdout, stderr
    assert compare(clean, embedded) is None


def test_a_flood_of_state_queries_is_refused_past_the_rate_limit_and_changes_no_estimate(ns, tmp_path):
    """`estimate/state` answers at most `limits.max_queries_per_s` (100/s, a bucket one second
    deep) and holds at most `max_pending_queries`: a client firing 600 queries at once gets some
    answers, the rest an error reply (never a hang), the estimator's diagnostics count them, and
    the estimates equal a run nobody queried."""
    out = tmp_path / "queried.mcap"
    proc, endpoint = launch(ns, out, "--rate", "2", "--duration", "16")
    session = zenoh.open(zenoh_config("client", [endpoint]))
    try:
        got = threading.Event()
        sub = session.declare_subscriber(f"{ns}/estimate/pose", lambda s: got.set())
        assert got.wait(60), "the run is producing estimates"
        sub.undeclare()
        pending = [session.get(f"{ns}/estimate/state", timeout=20.0) for _ in range(600)]
        replies = [r for handler in pending for r in handler]
    finally:
        session.close()
    answered = sum(1 for r in replies if r.ok is not None)
    refused = sum(1 for r in replies if r.err is not None)
    assert answered >= 1 and refused >= 1 and answered + refused == 600, (answered, refused)
    rc, _, stderr = finish(proc)
    assert rc == 0, stderr
    diags = [json.loads(d) for k, _, _, d in read_log(out).messages if k == f"{ns}/diag/estimator"]
    final = next(d for d in diags if d["final"])["state_queries"]
    assert final["answered"] == answered and final["refused_queue_full"] + final["refused_rate"] == refused
    clean = tmp_path / "clean.mcap"
    rc, _, stderr = finish(launch(ns, clean, "--rate", "0", "--duration", "16")[0])
    assert rc == 0, stderr
    assert compare(clean, out) is None


def _rss_bytes(pid: int) -> int:
    for line in pathlib.Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise AssertionError("no VmRSS")


def test_a_flood_of_a_hundred_thousand_hostile_messages_over_zenoh_leaves_the_estimator_rss_flat(ns, tmp_path):
    """The estimator process on a router, fed 100,000 hostile inputs over Zenoh (duplicates,
    impossible values, seqs out of reach, 10,000-observation scans, 5 MiB payloads) with
    blocking congestion control so every one arrives: each is a counted drop, and its resident
    memory after the flood is within 64 MiB of what it was after the first 10,000."""
    endpoint = free_tcp_endpoint()
    router = start(["router", "--listen", endpoint])
    assert router.stdout.readline().startswith("router ")
    estimator = start(["node", "estimator", "--ns", ns, "--connect", endpoint])
    session = zenoh.open(zenoh_config("client", [endpoint]))
    diag = []
    try:
        sub = session.declare_subscriber(f"{ns}/diag/estimator",
                                         lambda s: diag.append(json.loads(s.payload.to_bytes())))
        wait_for(lambda: list(session.liveliness().get(f"{ns}/alive/estimator", timeout=1.0)), 60, "the estimator")
        pubs = {k: session.declare_publisher(f"{ns}/{k}", congestion_control=zenoh.CongestionControl.BLOCK,
                                             reliability=zenoh.Reliability.RELIABLE) for k in ("odom", "scan")}
        real = Odometry(stamp_ns=100_000_000, seq=0, v=0.5, omega=0.0, dt=0.1)
        pubs["odom"].put(encode(real))
        wide = encode(RangeBearingScan(stamp_ns=1, seq=0, observations=[RangeBearing(range=1.0, bearing=0.0)] * 10_001))
        absurd = encode(Odometry(stamp_ns=200_000_000, seq=1, v=1e200, omega=0.0, dt=0.1))
        huge = b"[" + b"1," * (5 << 19) + b"1]"
        dropped = lambda: max((sum(d["drops"].values()) for d in diag), default=0)
        rss = {}
        for i in range(100_000):
            if i % 1000 == 500:
                pubs["scan"].put(wide if i % 2000 == 500 else huge)
            elif i % 3 == 2:
                pubs["odom"].put(encode(Odometry(stamp_ns=10**15 + i, seq=10**6 + i, v=0.1, omega=0.0, dt=0.1)))
            else:
                pubs["odom"].put(encode(real) if i % 2 else absurd)
            if i + 1 in (10_000, 100_000):
                wait_for(lambda: dropped() >= i + 1, 300, f"the estimator to take {i + 1} inputs")
                rss[i + 1] = _rss_bytes(estimator.pid)
        sub.undeclare()
    finally:
        session.close()
    assert dropped() == 100_000
    assert rss[100_000] - rss[10_000] < 64 << 20, rss
    estimator.send_signal(signal.SIGINT)
    assert estimator.wait(timeout=60) in (0, 130)
    router.send_signal(signal.SIGINT)
    assert router.wait(timeout=30) == 0


@pytest.mark.parametrize("rate, secured", [(0, False), (20, False), (0, True)], ids=["flat-out", "20x", "acl"])
def test_a_sigkilled_estimator_is_restarted_and_the_log_equals_an_uninterrupted_run(ns, tmp_path, rate, secured):
    """SIGKILL of the estimator at a random point of a flat-out run, of one paced at 20x, and of
    one under `zslam acl`'s access control: the launcher restarts it, it resumes from its newest
    checkpoint that the recorder's estimates cover (every 200 inputs here) plus the inputs
    recorded since, and the log's estimates are byte for byte those of a run nobody killed; the
    run is complete and exits 0."""
    kill_after = random.Random().randint(50, 4000)  # estimates seen before the kill (of 6,001 poses)
    out = tmp_path / "killed.mcap"
    acl, client = [], None
    if secured:
        res = subprocess.run([*ZSLAM, "acl", "--out", str(tmp_path / "acl"), "--ns", ns], cwd=ROOT,
                             capture_output=True, text=True, timeout=60)
        assert res.returncode == 0, res.stderr
        acl, client = ["--zenoh-config", str(tmp_path / "acl")], str(tmp_path / "acl" / "client.json5")
    proc, endpoint = launch(ns, out, "--rate", str(rate), "--duration", "300", "--checkpoint-every", "200", *acl)
    session = zenoh.open(zenoh_config("client", [endpoint], (), client))
    try:
        seen = []
        sub = session.declare_subscriber(f"{ns}/estimate/pose", lambda s: seen.append(1))
        wait_for(lambda: len(seen) >= kill_after or proc.poll() is not None, 120, f"{kill_after} estimates")
        sub.undeclare()
    finally:
        session.close()
    victim = _pid_of(proc, "estimator")
    os.kill(victim, signal.SIGKILL)
    rc, stdout, stderr = finish(proc, timeout=300)
    assert rc == 0 and "complete: every stream" in stdout, (kill_after, stderr[-3000:])
    assert "restarting it to resume" in stderr and "caught up on" in stderr, stderr[-3000:]
    if kill_after >= 1000:  # checkpoints were saved, and the recorder is never 800 estimates behind
        assert "resumed from the checkpoint after" in stderr, (kill_after, stderr[-3000:])
    clean = tmp_path / "clean.mcap"
    rc, _, stderr = finish(launch(ns, clean, "--rate", "0", "--duration", "300")[0])
    assert rc == 0, stderr
    assert compare(clean, out) is None, kill_after
    assert data_counts(clean) == data_counts(out)


def _ip(*argv) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *argv], capture_output=True, text=True, timeout=30)


def test_router_estimator_and_the_other_nodes_in_separate_network_namespaces_give_the_local_log(ns, tmp_path):
    """Three hosts as Linux network namespaces joined by veth links: the router in one (two
    subnets), the estimator alone in another, the launcher with the other nodes in a third. No
    address outside the namespaces is used. The log equals a local run's."""
    tag = uuid.uuid4().hex[:6]
    router_ns, est_ns, rest_ns = f"zr{tag}", f"ze{tag}", f"zo{tag}"
    if os.geteuid() != 0 or _ip("netns", "add", router_ns).returncode != 0:
        pytest.skip("creating network namespaces needs root and a kernel that allows it (ip netns add failed)")
    procs = []
    try:
        for name in (est_ns, rest_ns):
            assert _ip("netns", "add", name).returncode == 0
        links = ((f"vre{tag}", f"ver{tag}", est_ns, "10.201.1"), (f"vro{tag}", f"vor{tag}", rest_ns, "10.201.2"))
        for near, far, other, net in links:
            for argv in (("link", "add", near, "type", "veth", "peer", "name", far),
                         ("link", "set", near, "netns", router_ns), ("link", "set", far, "netns", other),
                         ("-n", router_ns, "addr", "add", f"{net}.1/24", "dev", near),
                         ("-n", other, "addr", "add", f"{net}.2/24", "dev", far),
                         ("-n", router_ns, "link", "set", near, "up"), ("-n", other, "link", "set", far, "up")):
                res = _ip(*argv)
                assert res.returncode == 0, (argv, res.stderr)
        for name in (router_ns, est_ns, rest_ns):
            _ip("-n", name, "link", "set", "lo", "up")

        def inside(netns, *argv):
            proc = subprocess.Popen(["ip", "netns", "exec", netns, *ZSLAM, *argv], cwd=ROOT, stdout=subprocess.PIPE,
                                    stderr=subprocess.PIPE, text=True)
            procs.append(proc)
            _STARTED.append(proc)
            return proc

        router = inside(router_ns, "router", "--listen", "tcp/10.201.1.1:7447", "--listen", "tcp/10.201.2.1:7447")
        assert router.stdout.readline().startswith("router ")
        estimator = inside(est_ns, "node", "estimator", "--ns", ns, "--connect", "tcp/10.201.1.1:7447")
        out = tmp_path / "three_hosts.mcap"
        run = inside(rest_ns, "launch", "--ns", ns, "--connect", "tcp/10.201.2.1:7447", "--elsewhere", "estimator",
                     "--rate", "0", "--duration", "20", "--out", str(out))
        rc, stdout, stderr = finish(run)
        assert rc == 0 and "complete: every stream" in stdout, stderr
        assert estimator.wait(timeout=30) == 0  # it ends by itself once its inputs have ended
        local = tmp_path / "local.mcap"
        rc, _, stderr = finish(launch(ns, local, "--rate", "0", "--duration", "20")[0])
        assert rc == 0, stderr
        assert compare(local, out) is None
        assert data_counts(local) == data_counts(out)
    finally:
        for proc in procs:
            kill_tree(proc)
        for name in (router_ns, est_ns, rest_ns):
            _ip("netns", "del", name)


def test_a_standalone_router_carries_a_launch_that_connects_to_it(ns, tmp_path):
    """`zslam router` as another host would run it; `zslam launch --connect` puts every node on it."""
    endpoint = free_tcp_endpoint()
    router = start(["router", "--listen", endpoint])
    assert router.stdout.readline().startswith("router ")  # it is listening
    out = tmp_path / "run.mcap"
    proc = start(["launch", "--ns", ns, "--out", str(out), "--connect", endpoint, "--rate", "0", "--duration", "20"])
    rc, stdout, stderr = finish(proc)
    assert rc == 0 and "complete: every stream" in stdout, stderr
    router.send_signal(signal.SIGINT)
    assert router.wait(timeout=30) == 0


def test_a_zenoh_config_file_keeps_the_loopback_hardening_it_does_not_override(tmp_path):
    """An auth-only config (nothing about scouting or listening) must not turn on Zenoh's
    defaults: multicast scouting and listening on every interface. What the file sets, it keeps."""
    bare = tmp_path / "auth.json5"
    bare.write_text('{ transport: { auth: { usrpwd: { user: "u", password: "p" } } } }')
    conf = zenoh_config("client", ["tcp/127.0.0.1:7447"], (), str(bare))
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is False
    assert json.loads(conf.get_json("listen/endpoints")) == []
    explicit = tmp_path / "open.json5"
    explicit.write_text('{ scouting: { multicast: { enabled: true } }, listen: { endpoints: ["tcp/127.0.0.1:0"] } }')
    conf = zenoh_config("peer", (), (), str(explicit))
    assert json.loads(conf.get_json("scouting/multicast/enabled")) is True
    assert json.loads(conf.get_json("listen/endpoints")) == ["tcp/127.0.0.1:0"]


def test_a_resumed_estimator_asks_the_recorder_again_for_inputs_it_lacked_in_its_answer(ns, tmp_path):
    """Inputs sent before a resumed estimator subscribed can reach the recorder after it answered:
    the estimator sees the hole they leave in the seqs, asks the recorder again, and its estimates
    are those of an uninterrupted run. The recorder here is the test's: its first answer holds
    only part of what was sent before the estimator came up."""
    scenario_file = tmp_path / "small.toml"
    scenario_file.write_text(SMALL_SCENARIO)
    keys = Keys(ns)
    inputs = [(k, d) for k, d in generate_inputs(small_scenario(), keys) if k in (keys.odom, keys.scan)]
    _, reference = run_estimator(small_scenario(), keys, inputs, eos=False)
    held, answered_first = len(inputs) // 2, len(inputs) // 4  # sent before it subscribed / in the first answer
    asked = []

    def on_query(query):
        start = json.loads(query.payload.to_bytes())["from"]
        pool = inputs[:answered_first if not asked else held]
        asked.append(start)
        chosen = [(k, d.decode()) for k, d in pool if decode(Header, d).seq >= start.get(keys.suffix(k), 0)]
        counts = {k: sum(1 for kk, _ in pool if kk == k) for k in (keys.odom, keys.scan)}
        query.reply(keys.recorder_inputs, json.dumps({"part": 0, "parts": 1, "inputs": chosen, "last_seq": {},
                                                      "counts": counts}).encode())
        query.drop()

    endpoint = free_tcp_endpoint()
    router = start(["router", "--listen", endpoint])
    assert router.stdout.readline().startswith("router ")
    session = zenoh.open(zenoh_config("client", [endpoint]))
    poses = []
    try:
        recorder = session.declare_queryable(keys.recorder_inputs, on_query)
        sub = session.declare_subscriber(keys.estimate_pose, lambda s: poses.append(s.payload.to_bytes()))
        estimator = start(["node", "estimator", "--ns", ns, "--connect", endpoint, "--resume",
                           "--scenario", str(scenario_file)])
        wait_for(lambda: list(session.liveliness().get(keys.alive("estimator"), timeout=1.0)), 60, "the estimator")
        pubs = {k: session.declare_publisher(k, congestion_control=zenoh.CongestionControl.BLOCK,
                                             reliability=zenoh.Reliability.RELIABLE) for k in (keys.odom, keys.scan)}
        for key, data in inputs[held:]:
            pubs[key].put(data)
        for node, stream in (("sim", "odom"), ("sensor", "scan")):
            last = max(decode(Header, d).seq for k, d in inputs if k == f"{ns}/{stream}")
            session.put(keys.eos(node), encode(EndOfStream(stamp_ns=0, seq=0, stream=stream, last_seq=last,
                                                           last_stamp_ns=0)))
        expected = [d for k, d in reference if k == keys.estimate_pose]
        wait_for(lambda: len(poses) >= len(expected) or estimator.poll() is not None, 120, "every estimate")
        assert estimator.wait(timeout=60) == 0, estimator.stderr.read()[-2000:]
        wait_for(lambda: len(poses) >= len(expected), 30, "the last estimates in flight")
        sub.undeclare()
        recorder.undeclare()
    finally:
        session.close()
    assert len(asked) >= 2 and not any(asked[0].values()) and min(asked[1].values()) > 0, asked
    assert poses == expected
    router.send_signal(signal.SIGINT)
    assert router.wait(timeout=30) == 0
