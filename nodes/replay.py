"""``zslam replay``: feed a log's recorded inputs (odom and scan only) to a fresh estimator.

Over Zenoh by default (a real estimator process behind its own loopback router, lossless
transport, flat out or paced by --rate), or straight into the same :class:`EstimatorLogic`
with --in-process. Either way the new log holds the replayed inputs and the new estimates, and
``zslam diff`` can compare them with the original byte for byte.
"""

import asyncio
import contextlib
import os
import pathlib
import subprocess
import sys
import tempfile
import time

import numpy as np

from nodes import common
from nodes.estimator import EstimatorLogic
from nodes.mcaplog import McapRecorder, read_log
from nodes.runtime import (
    Inbox,
    Publishers,
    UserError,
    free_tcp_endpoint,
    log,
    open_session,
    zenoh_config,
)
from schemas import EndOfStream, Header, Keys, Odometry, RangeBearingScan, SchemaError, decode, encode
from schemas.scenario import Scenario, ScenarioError, parse_scenario

RANK = {"odom": 0, "scan": 1}


class ReplayInputs:
    """A log's odom and scan payloads in delivery order, and the config to replay them with."""

    def __init__(self, path, scenario_override: str | None = None, ns: str | None = None):
        contents = read_log(path)
        self.source_complete = contents.complete
        if not contents.complete:
            log.warning("%s was cut short (%s): replaying up to its last complete chunk", path, contents.error)
        self.log_ns = _find_namespace(contents)
        self.keys = Keys(ns or self.log_ns)
        self.scenario, self.scenario_text = _scenario(contents, scenario_override)
        self.metadata = dict(contents.metadata.get("zslam", {}))
        events = []
        self.truth = []  # (suffix, stamp, seq, data): copied to the output for evaluation, never fed
        for topic, stamp, seq, data in contents.messages:
            stream = topic[len(self.log_ns) + 1:] if topic.startswith(self.log_ns + "/") else None
            if stream in RANK:
                events.append((stamp, RANK[stream], seq, len(events), stream, data))
            elif stream is not None and stream.startswith("truth/"):
                self.truth.append((stream, stamp, seq, data))
        events.sort()
        self.events = [(stream, data) for *_, stream, data in events]
        self.last_seq = {"odom": -1, "scan": -1}
        self.last_stamp = {"odom": -1, "scan": -1}
        for stream, data in self.events:
            kind = Odometry if stream == "odom" else RangeBearingScan
            try:
                m = decode(kind, data)
            except SchemaError:
                continue
            if m.seq > self.last_seq[stream]:
                self.last_seq[stream], self.last_stamp[stream] = m.seq, m.stamp_ns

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


def _find_namespace(contents) -> str:
    for topic in contents.channels:
        for suffix in ("/odom", "/scan"):
            if topic.endswith(suffix):
                return topic[: -len(suffix)]
    raise UserError("log has no odom or scan channel to replay")


def _scenario(contents, override: str | None) -> tuple[Scenario, str]:
    if override:
        _, scenario, text = common.load(override)
        return scenario, text
    text = contents.metadata.get("zslam", {}).get("scenario_toml")
    if text is None:
        text = next((d.decode() for n, d in contents.attachments.items() if n.endswith(".toml")), None)
    if text is None:
        log.info("log carries no scenario: using the default estimator configuration")
        return Scenario(), ""
    try:
        return parse_scenario(text, "scenario stored in the log"), text
    except ScenarioError as exc:
        raise UserError(str(exc)) from None


def output_metadata(inputs: ReplayInputs, command_line: str, mode: str) -> dict[str, str]:
    """The metadata of a log made from ``inputs``' log (by replay, or ``mode`` 'smooth')."""
    meta = common.run_metadata(inputs.scenario, inputs.scenario_text, command_line, inputs.keys.ns)
    meta["replay_of"] = inputs.metadata.get("command_line", "")
    meta["replay_mode"] = mode
    return meta


def estimator_logic(inputs: ReplayInputs, association: str | None = None) -> EstimatorLogic:
    """A fresh estimator with the log's configuration (``association`` overrides its policy)."""
    cfg = inputs.scenario.estimator
    if association:
        cfg.association = association
    return EstimatorLogic(cfg, inputs.keys, inputs.scenario.robot.initial_pose)


def feed(logic: EstimatorLogic, inputs: ReplayInputs, order, progress: common.Progress | None = None):
    """The (stream, bytes) inputs in ``order`` straight into ``logic``: yields (input key, input
    bytes, the outputs it released) per input, then (None, None, the end-of-stream outputs)."""
    for i, (stream, data) in enumerate(order):
        key = inputs.key(stream)
        yield key, data, logic.on_input(key, data)
        if progress and i % 500 == 0:
            progress.update(i)
    tail = []
    for stream in ("odom", "scan"):
        tail += logic.end_stream(stream)
    yield None, None, tail + logic.finish()


def replay_in_process(inputs: ReplayInputs, out_path, command_line: str = "", jitter_window: int = 0,
                      association: str | None = None, progress: common.Progress | None = None) -> dict:
    """Feed the inputs straight into EstimatorLogic and write the new log; returns counts."""
    logic = estimator_logic(inputs, association)
    rec = McapRecorder(out_path, inputs.keys, output_metadata(inputs, command_line, "in-process"))
    inputs.copy_truth(rec)
    t0 = time.perf_counter()
    order = inputs.delivery_order(jitter_window)
    try:
        for key, data, released in feed(logic, inputs, order, progress):
            if key is None:
                for k, msg in inputs.eos_messages():
                    rec.write(k, encode(msg))
            else:
                rec.write(key, data)
            for k, d in released:
                rec.write(k, d)
    finally:
        rec.finish()
    return {"events": len(order), "seconds": time.perf_counter() - t0, "drops": logic.drops.counts}


async def replay_zenoh(inputs: ReplayInputs, out_path, rate: float = 0.0, command_line: str = "",
                       jitter_window: int = 0, association: str | None = None, connect=(),
                       zenoh_config_file: str | None = None, progress: common.Progress | None = None,
                       timeout: float = 120.0) -> dict:
    """Publish the inputs to a fresh estimator process and record what it answers."""
    keys = inputs.keys
    if connect:
        conf = zenoh_config("client", connect, (), zenoh_config_file)
        endpoints = list(connect)
    else:
        endpoints = [free_tcp_endpoint()]
        conf = zenoh_config("router", (), endpoints, zenoh_config_file)
    session = await asyncio.to_thread(open_session, conf)
    loop = asyncio.get_running_loop()
    inbox = Inbox(loop)
    alive = asyncio.Event()
    live = session.liveliness().declare_subscriber(
        keys.alive("estimator"), lambda s: loop.call_soon_threadsafe(alive.set), history=True)
    subs = [inbox.subscribe(session, keys.estimates), inbox.subscribe(session, keys.eos("estimator")),
            inbox.subscribe(session, keys.diag("estimator"))]
    pubs = Publishers(session)
    rec = McapRecorder(out_path, keys, output_metadata(inputs, command_line, "zenoh"))
    inputs.copy_truth(rec)
    with tempfile.NamedTemporaryFile("w", suffix=".toml", delete=False) as f:
        f.write(inputs.scenario_text)
        scenario_file = f.name
    argv = [sys.executable, "-m", "nodes", "node", "estimator", "--ns", keys.ns,
            *sum((["--connect", e] for e in endpoints), [])]
    if inputs.scenario_text:
        argv += ["--scenario", scenario_file]
    if association:
        argv += ["--association", association]
    if zenoh_config_file:
        argv += ["--zenoh-config", zenoh_config_file]
    proc = subprocess.Popen(argv, env={**os.environ, "OPENBLAS_NUM_THREADS": "1"}, stdin=subprocess.DEVNULL,
                            start_new_session=True)
    order = inputs.delivery_order(jitter_window)
    try:
        await _wait(alive, proc, 60.0, "estimator did not come up")
        await pubs.wait_matching([keys.odom, keys.scan])
        t0 = time.perf_counter()
        rec_task = asyncio.ensure_future(_record(inbox, rec, keys))
        stamps = [_stamp_or_none(d) for _, d in order] if rate > 0 else []
        wall0, stamp0 = time.monotonic(), next((s for s in stamps if s is not None), 0)
        for i, (stream, data) in enumerate(order):
            key = inputs.key(stream)
            if rate > 0 and stamps[i] is not None:
                delay = wall0 + (stamps[i] - stamp0) / 1e9 / rate - time.monotonic()
                if delay > 0:
                    await asyncio.sleep(delay)
            pubs.put_bytes(key, data, "Odometry" if stream == "odom" else "RangeBearingScan")
            rec.write(key, data)
            if i % 200 == 0:
                await asyncio.sleep(0)
                if progress:
                    progress.update(i)
                if proc.poll() is not None:
                    raise UserError(f"estimator exited during replay (exit code {proc.returncode})")
        for key, msg in inputs.eos_messages():
            rec.write(key, pubs.put(key, msg))
        try:
            await asyncio.wait_for(asyncio.shield(rec_task), timeout)
        except TimeoutError:
            raise UserError(f"estimator did not finish within {timeout:.0f} s") from None
        seconds = time.perf_counter() - t0
    finally:
        with contextlib.suppress(subprocess.TimeoutExpired):
            await asyncio.to_thread(proc.wait, 5.0)  # it exits by itself after its end of stream
        if proc.poll() is None:
            proc.send_signal(2)
            try:
                await asyncio.wait_for(asyncio.to_thread(proc.wait), 10)
            except TimeoutError:
                proc.kill()
                proc.wait()
        rec.finish()
        for s in subs:
            s.undeclare()
        live.undeclare()
        pubs.undeclare()
        session.close()
        os.unlink(scenario_file)
    return {"events": len(order), "seconds": seconds, "estimator_exit": proc.returncode}


def _stamp_or_none(data: bytes) -> int | None:
    try:
        return decode(Header, data).stamp_ns
    except SchemaError:
        return None


async def _wait(event: asyncio.Event, proc, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while not event.is_set():
        if proc.poll() is not None:
            raise UserError(f"{what} (exit code {proc.returncode})")
        if time.monotonic() > deadline:
            raise UserError(f"{what} within {timeout:.0f} s")
        await asyncio.sleep(0.02)


async def _record(inbox: Inbox, rec: McapRecorder, keys: Keys) -> None:
    """Record the estimator's messages until its end-of-stream markers and data are all in."""
    awaited: dict[str, int] = {}
    max_seq: dict[str, int] = {}
    streams = {"estimate/pose", "estimate/map", "estimate/stats"}
    eos_key = keys.eos("estimator")
    while True:
        item = await inbox.next()
        if item is None:
            return
        key, data = item
        seq = rec.write(key, data)
        if seq is not None:
            max_seq[key] = max(seq, max_seq.get(key, -1))
        if key == eos_key:
            try:
                eos = decode(EndOfStream, data)
                awaited[f"{keys.ns}/{eos.stream}"] = eos.last_seq
            except SchemaError:
                pass
        if len(awaited) == len(streams) and all(max_seq.get(k, -1) >= s for k, s in awaited.items()):
            return


def default_out(log_path) -> pathlib.Path:
    p = pathlib.Path(log_path)
    return pathlib.Path("logs") / f"{p.stem}.replay.mcap"


def run(args) -> int:
    inputs = ReplayInputs(args.log, args.scenario, args.ns)
    out = pathlib.Path(args.out) if args.out else default_out(args.log)
    if out.resolve() == pathlib.Path(args.log).resolve():
        raise UserError("--out must differ from the log being replayed")
    command_line = " ".join(["zslam", *sys.argv[1:]])
    progress = common.Progress("replay", len(inputs.events), " events")
    try:
        if args.in_process:
            res = replay_in_process(inputs, out, command_line, args.jitter_window, args.association, progress)
        else:
            res = asyncio.run(replay_zenoh(inputs, out, args.rate, command_line, args.jitter_window,
                                           args.association, args.connect, args.zenoh_config, progress))
    finally:
        progress.close()
    rate = res["events"] / res["seconds"] if res["seconds"] > 0 else float("inf")
    print(f"replayed {res['events']} input events in {res['seconds']:.2f} s ({rate:.0f} events/s) -> {out}")
    return 0
