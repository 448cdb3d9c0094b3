"""MCAP layout, reading back, and logs cut short by a killed writer."""

import json
import os
import signal
import subprocess
import sys
import textwrap

from mcap.reader import make_reader

from nodes.inprocess import generate_inputs, run_estimator
from nodes.mcapwriter import McapRecorder
from schemas import Keys, Odometry, encode
from tests.helpers import small_scenario
from zslam.diff import compare
from zslam.info import summarize
from zslam.logread import read_log
from zslam.replay import ReplayInputs, replay_in_process

KEYS = Keys("m")


def write_run(path, scenario):
    inputs = generate_inputs(scenario, KEYS)
    _, outputs = run_estimator(scenario, KEYS, inputs)
    rec = McapRecorder(path, KEYS, {"scenario": "small", "seed": "3"}, [("s.toml", "application/toml", b"seed=3")])
    for k, d in inputs + outputs:
        rec.write(k, d)
    rec.write(KEYS.diag("estimator"), b'{"queue_depth": 0}')
    assert rec.write(KEYS.odom, b"garbage") is None
    rec.finish()
    return inputs, outputs


def test_layout_channels_schemas_times_and_metadata(tmp_path):
    path = tmp_path / "run.mcap"
    inputs, outputs = write_run(path, small_scenario())
    with open(path, "rb") as f:
        reader = make_reader(f)
        summary = reader.get_summary()
        topics = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
        assert topics[KEYS.odom].name == "Odometry" and topics[KEYS.odom].encoding == "jsonschema"
        assert json.loads(topics[KEYS.estimate_pose].data)["title"] == "PoseEstimate"
        assert all(c.message_encoding == "json" for c in summary.channels.values())
        for _schema, _channel, message in reader.iter_messages(topics=[KEYS.odom]):
            body = json.loads(message.data)
            assert message.log_time == message.publish_time == body["stamp_ns"]
            assert message.sequence == body["seq"]
        meta = {m.name: m.metadata for m in reader.iter_metadata()}
        assert meta["zslam"]["seed"] == "3"
        assert [a.name for a in reader.iter_attachments()] == ["s.toml"]
    contents = read_log(path)
    assert contents.complete
    assert [d for k, _, _, d in contents.messages if k in (KEYS.odom, KEYS.scan)] == [
        d for k, d in inputs if k in (KEYS.odom, KEYS.scan)]


WRITER = textwrap.dedent("""
    import sys, time
    from nodes.mcapwriter import McapRecorder
    from schemas import Keys, Odometry, encode
    keys = Keys("m")
    rec = McapRecorder(sys.argv[1], keys)
    for seq in range(100000):
        rec.write(keys.odom, encode(Odometry(stamp_ns=(seq + 1) * 10**8, seq=seq, v=1.0, omega=0.0, dt=0.1)))
        if seq == 2999:
            rec.flush()
            print("flushed", flush=True)
            time.sleep(60)
""")


def test_a_log_cut_by_sigkill_is_readable_and_replays_up_to_the_cut(tmp_path):
    path = tmp_path / "cut.mcap"
    proc = subprocess.Popen([sys.executable, "-c", WRITER, str(path)], stdout=subprocess.PIPE, text=True,
                            cwd=os.path.dirname(os.path.dirname(__file__)))
    try:
        assert proc.stdout.readline().strip() == "flushed"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    with open(path, "rb") as f:
        try:
            list(make_reader(f).iter_messages())
            indexed_ok = True
        except Exception:
            indexed_ok = False
    assert not indexed_ok  # the indexed reader refuses it, as STACK.md says
    info = summarize(path)
    assert info["complete"] is False and info["cut_short"]
    assert info["channels"][KEYS.odom]["count"] == 3000
    inputs = ReplayInputs(path)
    assert not inputs.source_complete and len(inputs.events) == 3000
    res = replay_in_process(inputs, tmp_path / "again.mcap")
    assert res["events"] == 3000
    assert read_log(tmp_path / "again.mcap").complete


def test_in_process_replay_reproduces_the_estimates(tmp_path):
    write_run(tmp_path / "a.mcap", small_scenario())
    replay_in_process(ReplayInputs(tmp_path / "a.mcap", scenario_override=None), tmp_path / "b.mcap")
    # the log stores only a minimal scenario attachment; its [estimator] defaults are the run's too
    assert compare(tmp_path / "a.mcap", tmp_path / "b.mcap") is None


def test_a_recorder_reads_its_own_file_back_up_to_its_last_flush(tmp_path):
    """What a resuming estimator is served: the messages flushed so far, without a summary."""
    from nodes.mcapwriter import read_back

    keys = Keys("t")
    path = tmp_path / "live.mcap"
    rec = McapRecorder(path, keys, {})
    odom = lambda i: encode(Odometry(stamp_ns=i + 1, seq=i, v=0.1, omega=0.0, dt=0.1))
    for i in range(5):
        rec.write(keys.odom, odom(i))
    rec.flush()
    assert [(t, s) for t, s, _ in read_back(path)] == [(keys.odom, i) for i in range(5)]
    for i in range(5, 9):
        rec.write(keys.odom, odom(i))
    assert len(list(read_back(path))) == 5  # not flushed yet
    rec.flush()
    assert [d for *_, d in read_back(path)] == [odom(i) for i in range(9)]
    rec.finish()
    assert len(list(read_back(path))) == 9
