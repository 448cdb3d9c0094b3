"""``zslam replay``: feed a log's recorded inputs (odom and scan only) to a fresh estimator.

Over Zenoh by default (a real estimator process behind its own loopback router, lossless
transport, flat out or paced by --rate), or straight into the same :class:`EstimatorLogic`
with --in-process. Either way the new log holds the replayed inputs and the new estimates, and
``zslam diff`` can compare them with the original byte for byte.
"""

import argparse
import asyncio
import contextlib
import os
import pathlib
import subprocess
import sys
import tempfile
import time

import numpy as np

from nodes.estimator import EstimatorLogic
from nodes.mcapwriter import McapRecorder
from nodes.reorder import RANKS, format_runs, gaps, run_length
from nodes.support import PARENT_ENV, add_zenoh_arguments, log
from schemas import EndOfStream, Header, Keys, SchemaError, decode, encode
from schemas.errors import ZslamError
from schemas.scenario import Scenario, with_estimator
from slamcore.blas import one_blas_thread
from zslam import common
from zslam.logread import LogCheck, estimator_overrides_of, read_log, scenario_of


class ReplayInputs:
    """A log's odom and scan payloads in delivery order, and the config to replay them with."""

    def __init__(self, path, scenario_override: str | None = None, ns: str | None = None,
                 estimator: dict | None = None):
        """``scenario_override``: a scenario file or name to take the config from instead of the
        log's; ``estimator``: estimator settings to change over it (``--method`` and peers)."""
        contents = read_log(path)
        self.source_complete = contents.complete
        if not contents.complete:
            log.warning("%s was %s: replaying the messages that could be read", path, contents.damage)
        self.log_ns = _find_namespace(contents)
        self.keys = Keys(ns or self.log_ns)
        self.scenario, self.scenario_text = _scenario(contents, scenario_override)
        # what the estimator runs with beyond the scenario text: the log's own overrides (kept
        # unless another scenario is given), then the caller's
        self.overrides = {**({} if scenario_override else estimator_overrides_of(contents)), **(estimator or {})}
        self.scenario = with_estimator(self.scenario, estimator or {})
        self.metadata = dict(contents.metadata.get("zslam", {}))
        self.truth = []  # (suffix, stamp, seq, data): copied to the output for evaluation, never fed
        self.events: list[tuple[str, bytes]] = []  # (stream, data) in the log's order: arrival order
        self.last_seq = {"odom": -1, "scan": -1}
        self.last_stamp = {"odom": -1, "scan": -1}
        self.end_marker: dict[str, tuple[int, int]] = {}  # stream -> (last_seq, last_stamp) of its source
        seen: dict[str, set[int]] = {"odom": set(), "scan": set()}
        eos_prefix = self.log_ns + "/eos/"
        for topic, stamp, seq, data in contents.messages:
            stream = topic[len(self.log_ns) + 1:] if topic.startswith(self.log_ns + "/") else None
            if stream in RANKS:
                self.events.append((stream, data))
                try:
                    h = decode(Header, data)
                except SchemaError:
                    continue
                seen[stream].add(h.seq)
                if h.seq > self.last_seq[stream]:
                    self.last_seq[stream], self.last_stamp[stream] = h.seq, h.stamp_ns
            elif stream is not None and stream.startswith("truth/"):
                self.truth.append((stream, stamp, seq, data))
            elif topic.startswith(eos_prefix) and topic != eos_prefix + "estimator":
                try:
                    eos = decode(EndOfStream, data)
                except SchemaError:
                    continue
                if eos.stream in RANKS:
                    self.end_marker.setdefault(eos.stream, (eos.last_seq, eos.last_stamp_ns))
        for stream, (last_seq, last_stamp) in self.end_marker.items():
            self.last_seq[stream], self.last_stamp[stream] = last_seq, last_stamp
        # seqs the log lacks below its end: the replay cannot be complete (it says so at the end)
        self.holes = {s: gaps(sorted(seen[s]), 0, self.last_seq[s]) for s in RANKS}

    def copy_truth(self, rec: McapRecorder) -> None:
        """Ground truth of the source log into the output, so it can be evaluated on its own."""
        for suffix, stamp, seq, data in self.truth:
            rec.write(f"{self.keys.ns}/{suffix}", data, stamp, seq)

    def key(self, stream: str) -> str:
        return self.keys.odom if stream == "odom" else self.keys.scan

    def delivery_order(self, jitter_window: int = 0, seed: int = 0) -> list[tuple[str, bytes]]:
        """Events in log order, or (test hook) the two streams randomly interleaved while each
        keeps its own order and neither runs more than ``jitter_window`` events ahead."""
        if jitter_window <= 0:
            return list(self.events)
        rng = np.random.default_rng(seed)
        per = {"odom": [], "scan": []}
        for pos, (stream, data) in enumerate(self.events):
            per[stream].append((pos, stream, data))
        idx = {"odom": 0, "scan": 0}
        out = []
        while idx["odom"] < len(per["odom"]) or idx["scan"] < len(per["scan"]):
            heads = {s: per[s][idx[s]][0] for s in per if idx[s] < len(per[s])}
            choice = "odom" if rng.uniform() < 0.5 else "scan"
            if choice not in heads:
                choice = next(iter(heads))
            other = "scan" if choice == "odom" else "odom"
            if other in heads and heads[choice] - heads[other] > jitter_window:
                choice = other
            _, s, d = per[choice][idx[choice]]
            idx[choice] += 1
            out.append((s, d))
        return out

    def eos_messages(self) -> list[tuple[str, EndOfStream]]:
        key = self.keys.eos("replay")
        return [(key, EndOfStream(stamp_ns=max(0, self.last_stamp[s]), seq=i, stream=s,
                                  last_seq=self.last_seq[s], last_stamp_ns=self.last_stamp[s]))
                for i, s in enumerate(("odom", "scan"))]

    def record_input(self, rec: McapRecorder, key: str | None, data: bytes | None) -> None:
        """Write one input that :func:`feed` yielded, or, at its end (key None), the end markers."""
        if key is None:
            for k, msg in self.eos_messages():
                rec.write(k, encode(msg))
        else:
            rec.write(key, data)

    def warn_holes(self) -> None:
        for stream, holes in self.holes.items():
            if holes:
                log.warning("%s: the log lacks %d seq(s) below its last (%d): %s", stream, run_length(holes),
                            self.last_seq[stream], format_runs(holes))


def _find_namespace(contents) -> str:
    for topic in contents.channels:
        for suffix in ("/odom", "/scan"):
            if topic.endswith(suffix):
                return topic[: -len(suffix)]
    raise ZslamError("log has no odom or scan channel to replay")


def _scenario(contents, override: str | None) -> tuple[Scenario, str]:
    if override:
        _, scenario, text = common.load(override)
        return scenario, text
    scenario, text = scenario_of(contents)
    if not text:
        log.info("log carries no scenario: using the default estimator configuration")
    return scenario, text


def output_metadata(inputs: ReplayInputs, command_line: str, mode: str) -> dict[str, str]:
    """The metadata of a log made from ``inputs``' log (by replay, or ``mode`` 'smooth')."""
    meta = common.run_metadata(inputs.scenario, inputs.scenario_text, command_line, inputs.keys.ns,
                               inputs.overrides)
    meta["replay_of"] = inputs.metadata.get("command_line", "")
    meta["replay_mode"] = mode
    return meta


def estimator_logic(inputs: ReplayInputs) -> EstimatorLogic:
    """A fresh estimator with the replay's configuration; it computes no odometry step ahead
    (that only makes a live scan's estimate go out sooner; the outputs are the same bytes)."""
    return EstimatorLogic(inputs.scenario.estimator, inputs.keys, inputs.scenario.robot.initial_pose,
                          prepare_ahead=False)


def feed(logic: EstimatorLogic, inputs: ReplayInputs, order, progress: common.Progress | None = None):
    """The (stream, bytes) inputs in ``order`` straight into ``logic`` (with one BLAS thread, as
    the estimator node): yields (input key, input bytes, the outputs it released) per input, then
    (None, None, the end-of-stream outputs)."""
    with one_blas_thread():
        for i, (stream, data) in enumerate(order):
            key = inputs.key(stream)
            yield key, data, logic.on_input(key, data)
            if progress and i % 500 == 0:
                progress.update(i)
        tail = []
        for stream in ("odom", "scan"):
            tail += logic.end_stream(stream, inputs.last_seq[stream])
        yield None, None, tail + logic.finish()


def replay_in_process(inputs: ReplayInputs, out_path, command_line: str = "", jitter_window: int = 0,
                      progress: common.Progress | None = None) -> dict:
    """Feed the inputs straight into EstimatorLogic and write the new log; returns counts."""
    logic = estimator_logic(inputs)
    rec = McapRecorder(out_path, inputs.keys, output_metadata(inputs, command_line, "in-process"))
    inputs.copy_truth(rec)
    t0 = time.perf_counter()
    order = inputs.delivery_order(jitter_window)
    try:
        for key, data, released in feed(logic, inputs, order, progress):
            inputs.record_input(rec, key, data)
            for k, d in released:
                rec.write(k, d)
    finally:
        rec.finish()
    return {"events": len(order), "seconds": time.perf_counter() - t0, "drops": logic.drops.counts,
            "problems": logic.problems(), "landmarks_remapped": logic.remapped, "relocalised": logic.relocalised}


async def replay_zenoh(inputs: ReplayInputs, out_path, rate: float = 0.0, command_line: str = "",
                       jitter_window: int = 0, connect=(),
                       zenoh_config_file: str | None = None, progress: common.Progress | None = None,
                       estimator_slow_ms: float = 0.0, silence_limit: float = 60.0) -> dict:
    """Publish the inputs to a fresh estimator process and record what it answers.

    Lossless by construction: reliable BLOCK publishers, and flow control (never more than a
    window of inputs ahead of what the estimator acknowledged), so no queue can overflow however
    slow the estimator is. Completeness is decided by sequence numbers: the record ends when the
    estimator's end markers and every seq they announce are in. The only clock is a dead-estimator
    check: its process exits, its liveliness goes, or nothing at all (not even its once-a-second
    diagnostics) comes from it for ``silence_limit`` seconds."""
    from nodes.runtime import FlowControl, Inbox, Publishers, free_tcp_endpoint, open_session, zenoh_config

    keys = inputs.keys
    if connect:
        conf = zenoh_config("client", connect, (), zenoh_config_file)
        endpoints = list(connect)
    else:
        endpoints = [free_tcp_endpoint()]
        conf = zenoh_config("router", (), endpoints, zenoh_config_file)
    async with contextlib.AsyncExitStack() as stack:  # everything opened is closed however this ends: a
        # session left open keeps the process from exiting
        session = await asyncio.to_thread(open_session, conf)
        stack.callback(session.close)
        loop = asyncio.get_running_loop()
        inbox = Inbox(loop)
        alive = asyncio.Event()
        live = session.liveliness().declare_subscriber(
            keys.alive("estimator"), lambda s: loop.call_soon_threadsafe(alive.set), history=True)
        stack.callback(live.undeclare)
        for key in (keys.estimates, keys.eos("estimator"), keys.diag("estimator")):
            stack.callback(inbox.subscribe(session, key).undeclare)
        pubs = Publishers(session)
        stack.callback(pubs.undeclare)
        fc = FlowControl(session, keys, {"estimator": ["odom", "scan"]})
        stack.callback(fc.close)
        rec = McapRecorder(out_path, keys, output_metadata(inputs, command_line, "zenoh"))
        stack.callback(rec.finish)
        inputs.copy_truth(rec)
        with tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False) as f:
            f.write(inputs.scenario_text)
            scenario_file = f.name
        stack.callback(os.unlink, scenario_file)
        argv = [sys.executable, "-m", "zslam", "node", "estimator", "--ns", keys.ns,
                *sum((["--connect", e] for e in endpoints), [])]
        if inputs.scenario_text:
            argv += ["--scenario", scenario_file]
        argv += common.override_argv(inputs.overrides)
        if zenoh_config_file:
            argv += ["--zenoh-config", zenoh_config_file]
        if rate <= 0:  # flat out: throughput over each estimate's latency
            argv += ["--throughput"]
        if estimator_slow_ms:
            argv += ["--slow-ms", str(estimator_slow_ms)]
        proc = subprocess.Popen(argv, env={**os.environ, "OPENBLAS_NUM_THREADS": "1", PARENT_ENV: str(os.getpid())},
                                stdin=subprocess.DEVNULL,
                                start_new_session=True)
        eos_sent = False  # until then the estimator cannot finish by itself: stop it at once
        stack.push_async_callback(lambda: _stop_estimator(proc, 5.0 if eos_sent else 0.0))
        order = inputs.delivery_order(jitter_window)
        record = _Record(rec, keys)
        await _wait(alive, proc, 60.0, "estimator did not come up")
        await pubs.wait_matching(pubs.declare({keys.odom: "Odometry", keys.scan: "RangeBearingScan",
                                               keys.eos("replay"): "EndOfStream"}))
        t0 = time.perf_counter()
        rec_task = asyncio.ensure_future(record.run(inbox))
        stamps = [_stamp_or_none(d) for _, d in order] if rate > 0 else []
        wall0, stamp0 = time.monotonic(), next((s for s in stamps if s is not None), 0)
        for i, (stream, data) in enumerate(order):
            key = inputs.key(stream)
            if rate > 0 and stamps[i] is not None:
                delay = wall0 + (stamps[i] - stamp0) / 1e9 / rate - time.monotonic()
                if delay > 0:
                    await asyncio.sleep(delay)
            await fc.before_put(key)
            pubs.put_bytes(key, data, "Odometry" if stream == "odom" else "RangeBearingScan")
            rec.write(key, data)
            if i % 200 == 0:
                await asyncio.sleep(0)
                if progress:
                    progress.update(i)
                if proc.poll() is not None:
                    raise ZslamError(f"estimator exited during replay (exit code {proc.returncode})")
        await fc.drained()  # every input taken: a seq the estimator lacks now is lost, not late
        for key, msg in inputs.eos_messages():
            rec.write(key, pubs.put(key, msg))
        eos_sent = True
        await _until_done(rec_task, record, proc, fc, silence_limit)
        seconds = time.perf_counter() - t0
    return {"events": len(order), "seconds": seconds, "estimator_exit": proc.returncode,
            "problems": record.problems()}


async def _until_done(rec_task, record: "_Record", proc, fc, silence_limit: float) -> None:
    """Wait for the record to complete; fail loudly if the estimator is dead or silent."""
    while not rec_task.done():
        await asyncio.wait([rec_task], timeout=0.5)
        if rec_task.done():
            break
        if "estimator" in fc.gone:
            raise ZslamError("the estimator's Zenoh session went away before it finished")
        if proc.poll() is not None:
            await asyncio.wait([rec_task], timeout=2.0)  # what it sent before exiting
            if not rec_task.done():
                raise ZslamError(f"estimator exited (exit code {proc.returncode}) before its end-of-stream "
                                f"markers and data were all in")
        if time.monotonic() - record.last_message > silence_limit:
            raise ZslamError(f"nothing from the estimator for {silence_limit:.0f} s (not even diagnostics)")
    rec_task.result()


async def _stop_estimator(proc, grace: float) -> None:
    """Give the estimator ``grace`` seconds to exit (it does by itself after its end of stream),
    then stop it."""
    with contextlib.suppress(subprocess.TimeoutExpired):
        await asyncio.to_thread(proc.wait, grace)
    if proc.poll() is None:
        proc.send_signal(2)
        try:
            await asyncio.wait_for(asyncio.to_thread(proc.wait), 10)
        except TimeoutError:
            proc.kill()
            proc.wait()


def _stamp_or_none(data: bytes) -> int | None:
    try:
        return decode(Header, data).stamp_ns
    except SchemaError:
        return None


async def _wait(event: asyncio.Event, proc, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not event.is_set():
        if proc.poll() is not None:
            raise ZslamError(f"{what} (exit code {proc.returncode})")
        if time.monotonic() > deadline:
            raise ZslamError(f"{what} within {timeout:.0f} s")
        await asyncio.sleep(0.02)


class _Record:
    """The estimator's messages into the output log until its end markers, every seq they
    announce and its final diagnostics are in (a :class:`LogCheck`); remembers when anything
    last came from it."""

    def __init__(self, rec: McapRecorder, keys: Keys):
        self.rec = rec
        self.check = LogCheck(keys, [f"estimator:{s}" for s in ("estimate/pose", "estimate/map", "estimate/stats")])
        self.last_message = time.monotonic()

    async def run(self, inbox) -> None:
        while not self.check.complete():
            item = await inbox.next()
            if item is None:
                return
            self.last_message = time.monotonic()
            key, data = item
            seq = self.rec.write(key, data)
            if seq is not None:
                self.check.add(key, seq, data)

    def problems(self) -> list[str]:
        return self.check.problems()


def default_out(log_path) -> pathlib.Path:
    p = pathlib.Path(log_path)
    return pathlib.Path("logs") / f"{p.stem}.replay.mcap"


def add_arguments(parser) -> None:
    parser.description = ("Takes only the odom and scan channels of LOG; the estimator config comes from the "
                          "scenario stored in the log, or --scenario, or the defaults. Exits non-zero, naming "
                          "what was lost, unless every input was accounted for and every output is in.")
    parser.add_argument("log")
    parser.add_argument("--out", help="MCAP to write (default: logs/<LOG stem>.replay.mcap)")
    parser.add_argument("--rate", type=float, default=0.0, help="pace by stamps at this rate; 0 = as fast as possible")
    parser.add_argument("--in-process", action="store_true", help="run the estimator code in this process, no Zenoh")
    parser.add_argument("--scenario", help="scenario file or name whose [estimator] section to use")
    common.add_estimator_arguments(parser)
    parser.add_argument("--jitter-window", type=int, default=0, help=argparse.SUPPRESS)  # test hook
    parser.add_argument("--estimator-slow-ms", type=float, default=0.0, help=argparse.SUPPRESS)  # test hook
    add_zenoh_arguments(parser)
    parser.set_defaults(ns=None)


def run(args) -> int:
    common.check_rate(args.rate)
    inputs = ReplayInputs(args.log, args.scenario, args.ns, common.estimator_overrides(args))
    out = pathlib.Path(args.out) if args.out else default_out(args.log)
    if out.resolve() == pathlib.Path(args.log).resolve():
        raise ZslamError("--out must differ from the log being replayed")
    inputs.warn_holes()
    command_line = " ".join(["zslam", *sys.argv[1:]])
    progress = common.Progress("replay", len(inputs.events), " events")
    try:
        if args.in_process:
            res = replay_in_process(inputs, out, command_line, args.jitter_window, progress)
        else:
            res = asyncio.run(replay_zenoh(inputs, out, args.rate, command_line, args.jitter_window,
                                           args.connect, args.zenoh_config, progress,
                                           args.estimator_slow_ms))
    finally:
        progress.close()
    rate = res["events"] / res["seconds"] if res["seconds"] > 0 else float("inf")
    print(f"replayed {res['events']} input events in {res['seconds']:.2f} s ({rate:.0f} events/s) -> {out}")
    if res["problems"]:
        raise ZslamError(f"replay incomplete ({out} written): " + "; ".join(res["problems"]))
    return 0
