"""MCAP layout, reading back, and logs cut short by a killed writer."""

import io
import json
import os
import random
import signal
import subprocess
import sys
import textwrap

from mcap.reader import make_reader
from mcap.writer import CompressionType, Writer
from threadpoolctl import threadpool_limits

from nodes.inprocess import generate_inputs, run_estimator
from nodes.mcapwriter import ChunkedWriter, McapRecorder
from schemas import Keys, Odometry, encode
from schemas.scenario import parse_scenario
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


LARGE_MAP = """
name = "large map"
seed = 7
duration = 45.0
rate_hz = 10.0
[world.random]
count = 600
area = [-4.0, -4.0, 17.0, 17.0]
min_separation = 0.6
[robot]
commands = [{ duration = 10.0, v = 1.0, omega = 0.0 }, { duration = 2.0, v = 1.0, omega = 0.7853981633974483 }]
[sensor]
max_range = 2.5
"""


def test_a_large_map_gives_the_same_bytes_whatever_blas_threads_the_process_has(tmp_path):
    """OpenBLAS splits the products of a large map (here about 310 landmarks) over its threads,
    and their last bits change with the count. The estimator runs with one thread wherever it runs
    (the node, a replay in-process, ``run_estimator``), so in a process with two a run and an
    in-process replay give the bytes of a run made with one."""
    scenario = parse_scenario(LARGE_MAP)
    with threadpool_limits(limits=1, user_api="blas"):
        write_run(tmp_path / "one.mcap", scenario)
    with threadpool_limits(limits=2, user_api="blas"):
        write_run(tmp_path / "two.mcap", scenario)
        replay_in_process(ReplayInputs(tmp_path / "one.mcap"), tmp_path / "replayed.mcap")
    assert compare(tmp_path / "one.mcap", tmp_path / "two.mcap") is None
    assert compare(tmp_path / "one.mcap", tmp_path / "replayed.mcap") is None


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


def _writer_calls(writer, rnd: random.Random) -> None:
    """A random run of every call the recorder makes: attachments and metadata between chunks,
    channels registered as messages go, stamps out of order, flushes, empty and large payloads."""
    writer.start(profile="", library="zslam")
    writer.add_attachment(create_time=0, log_time=0, name="s.toml", media_type="application/toml", data=b"x = 1")
    writer.add_metadata("zslam", {"seed": "3"})
    schemas = [writer.register_schema(name=f"S{i}", encoding="jsonschema", data=b"{}") for i in range(2)]
    channels = []
    for _ in range(600):
        if not channels or rnd.random() < 0.02:
            channels.append(writer.register_channel(topic=f"m/t{len(channels)}", message_encoding="json",
                                                    schema_id=rnd.choice(schemas)))
        stamp = rnd.randrange(0, 2**40)
        writer.add_message(channel_id=rnd.choice(channels), log_time=stamp, publish_time=stamp,
                           sequence=rnd.randrange(2**32), data=rnd.randbytes(rnd.choice((0, 40, 700, 5000))))
        if rnd.random() < 0.01:
            writer.flush()
            writer.add_metadata("between", {"n": str(len(channels))})
    writer.finish()


def test_the_chunked_writer_writes_the_bytes_mcaps_writer_writes():
    ours, theirs = io.BytesIO(), io.BytesIO()
    _writer_calls(ChunkedWriter(ours, chunk_size=16 * 1024), random.Random(5))
    _writer_calls(Writer(theirs, compression=CompressionType.ZSTD, chunk_size=16 * 1024), random.Random(5))
    assert len(ours.getvalue()) > 100_000 and ours.getvalue() == theirs.getvalue()
    reader = make_reader(io.BytesIO(ours.getvalue()))
    assert sum(1 for _ in reader.iter_messages()) == 600
    assert reader.get_summary().statistics.chunk_count > 10
