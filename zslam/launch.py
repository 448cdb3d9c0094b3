"""``zslam launch``: the pipeline as separate OS processes around an embedded Zenoh router.

Order: the router (in this process, unless --connect names an external one), then recorder,
estimator and sensor; once their liveliness tokens are seen, the sim. At the end, or on Ctrl-C,
the sim stops first and the end-of-stream markers close the rest in order; a node that dies is
named, the others are stopped in the same order and the recorder still finishes its file.
"""

import asyncio
import contextlib
import datetime
import math
import os
import pathlib
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time

import zenoh

from nodes import world
from nodes.mcapwriter import check_writable
from nodes.runtime import open_session, zenoh_config
from nodes.support import DEFAULT_ENDPOINT, PARENT_ENV, add_zenoh_arguments, log
from schemas import (
    Keys,
    LandmarkLayout,
    MapEstimate,
    Pose2D,
    PoseEstimate,
    SchemaError,
    decode,
)
from schemas.errors import ScenarioError, ZslamError
from schemas.scenario import with_estimator
from zslam import common
from zslam.logread import LogCheck, LogReader

INTERRUPT_GRACE_S = 20.0  # after Ctrl-C, how long the nodes may take to finish from the end markers
NODE_ORDER = ("sim", "sensor", "estimator", "viewer", "recorder")  # shutdown order
RESTART_GRACE_S = 60.0  # how long the sources wait for a restarted estimator to come back
EXPECTED_EOS = ["sim:truth/pose", "sim:odom", "sensor:scan", "estimator:estimate/pose",
                "estimator:estimate/map", "estimator:estimate/stats"]


def default_log_path() -> pathlib.Path:
    stamp = datetime.datetime.now(datetime.UTC).strftime("%Y%m%dT%H%M%SZ")
    return pathlib.Path("logs") / f"{stamp}.mcap"


class Node:
    def __init__(self, name: str, argv: list[str], env: dict[str, str]):
        self.name = name
        self.argv = argv
        self.proc = subprocess.Popen(argv, env=env, start_new_session=True, stdin=subprocess.DEVNULL)
        self.signalled = False
        self.excused = False  # died after its work was recorded: its exit does not fail the run

    @property
    def returncode(self):
        return self.proc.poll()

    def signal(self, sig=signal.SIGINT) -> None:
        if self.proc.poll() is None:
            self.signalled = True
            with contextlib.suppress(ProcessLookupError):
                self.proc.send_signal(sig)

    async def wait(self, timeout: float) -> int | None:
        deadline = time.monotonic() + timeout
        while self.proc.poll() is None and time.monotonic() < deadline:
            await asyncio.sleep(0.05)
        return self.proc.poll()

    async def stop(self, grace: float = 10.0) -> int:
        """SIGINT, then SIGTERM, then SIGKILL: always returns with the process reaped."""
        for sig, wait in ((signal.SIGINT, grace), (signal.SIGTERM, 3.0), (signal.SIGKILL, 3.0)):
            if self.proc.poll() is not None:
                break
            self.signal(sig)
            await self.wait(wait)
        return self.proc.wait()


class Watcher:
    """The launcher's own view of the bus: liveliness and the latest truth/estimate (progress)."""

    def __init__(self, session: zenoh.Session, keys: Keys):
        self.keys = keys
        self.alive: set[str] = set()
        self.last_truth_ns = 0
        self.last_estimate: PoseEstimate | None = None
        self._prefix = keys.ns + "/alive/"  # before the subscriber: its history arrives on Zenoh's threads at once
        self._live = session.liveliness().declare_subscriber(self._prefix + "*", self._on_live, history=True)
        self._subs = [session.declare_subscriber(k, self._on_sample) for k in (keys.truth_pose, keys.estimate_pose)]

    def _on_live(self, sample: zenoh.Sample) -> None:
        name = str(sample.key_expr)[len(self._prefix):]
        if sample.kind == zenoh.SampleKind.PUT:
            self.alive.add(name)
        else:
            self.alive.discard(name)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        key = str(sample.key_expr)
        if key == self.keys.truth_pose:
            with contextlib.suppress(SchemaError):
                p = decode(Pose2D, sample.payload.to_bytes())
                self.last_truth_ns = p.stamp_ns
        elif key == self.keys.estimate_pose:
            with contextlib.suppress(SchemaError):
                self.last_estimate = decode(PoseEstimate, sample.payload.to_bytes())

    def close(self) -> None:
        for s in (self._live, *self._subs):
            with contextlib.suppress(Exception):
                s.undeclare()


def node_argv(name: str, args, endpoint_args: list[str], extra: list[str]) -> list[str]:
    config = ["--zenoh-config", common.zenoh_config_of(args.zenoh_config, name)] if args.zenoh_config else []
    return [sys.executable, "-m", "zslam", "node", name, "--ns", args.ns, *endpoint_args, *config, *extra]


async def launch(args) -> int:
    path, scenario, text = common.load(args.scenario)
    scenario = with_estimator(scenario, common.estimator_overrides(args))  # checked before anything starts
    common.override_duration(scenario, args.duration)
    common.check_rate(args.rate)
    try:
        world.landmarks(scenario)  # a world that cannot be built stops here, before any node or log
    except ScenarioError as exc:
        raise ScenarioError(f"{path}: {exc}") from None
    keys = Keys(args.ns)
    out = pathlib.Path(args.out) if args.out else default_log_path()
    check_writable(out)  # here, not as the recorder's failure to start
    if args.connect:
        endpoint_args = sum((["--connect", e] for e in args.connect), [])
        own = common.zenoh_config_of(args.zenoh_config, "launcher") if args.zenoh_config else None
        conf = zenoh_config("client", args.connect, (), own)
    else:
        listen = args.listen or [DEFAULT_ENDPOINT]
        endpoint_args = sum((["--connect", e] for e in listen), [])
        own = common.zenoh_config_of(args.zenoh_config, "router") if args.zenoh_config else None
        conf = zenoh_config("router", (), listen, own, low_latency=not args.zenoh_config)
    common.check_seconds("wait", args.wait)
    if args.estimator_restarts < 0:
        raise ZslamError("--estimator-restarts must be >= 0")
    if args.checkpoint_every < 1:
        raise ZslamError("--checkpoint-every must be >= 1")
    if args.zenoh_config and pathlib.Path(args.zenoh_config).is_dir():
        from zslam.acl import check_namespace

        check_namespace(args.zenoh_config, args.ns)
    for name in ("sim", "sensor", "estimator", "recorder", *(["viewer"] if args.view else [])):
        if args.zenoh_config and name not in args.elsewhere:
            common.zenoh_config_of(args.zenoh_config, name)  # every node's file exists before anything starts
    session = await asyncio.to_thread(open_session, conf)
    watcher = Watcher(session, keys)
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1", "PYTHONUNBUFFERED": "1", PARENT_ENV: str(os.getpid())}
    command_line = shlex.join(["zslam", *sys.argv[1:]])
    nodes: dict[str, Node] = {}
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    interrupts = 0

    def on_interrupt():
        nonlocal interrupts
        interrupts += 1
        stop.set()

    for sig in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(sig, on_interrupt)
    failure = None
    checkpoint_dir = None
    progress = common.Progress("sim", scenario.duration, " s")
    t_start = time.monotonic()
    try:
        scen = ["--scenario", str(path)]
        # the estimator runs with the command line's settings; the recorder stores them
        estimator_args = common.override_argv(common.estimator_overrides(args))
        nodes["recorder"] = Node("recorder", node_argv("recorder", args, endpoint_args, scen + [
            "--out", str(out), "--command-line", command_line, *([] if args.no_foxglove else ["--foxglove"]),
            *sum((["--expect-eos", e] for e in EXPECTED_EOS), []), "--expect-final-diag", "estimator",
            *estimator_args]), env)
        viewing = ["viewer"] if args.view else []
        sim_flow = _flow_args({"sensor": ["truth/pose"], "estimator": ["odom"],
                               "recorder": ["truth/landmarks", "truth/pose", "odom"],
                               **{v: ["truth/pose", "odom"] for v in viewing}})
        sensor_flow = _flow_args({"estimator": ["scan"], "recorder": ["scan", "truth/associations"],
                                  **{v: ["scan", "truth/associations"] for v in viewing}})
        if args.estimator_restarts:  # the sources wait for a restarted estimator instead of failing
            grace = ["--flow-grace", str(RESTART_GRACE_S)]
            sim_flow, sensor_flow = sim_flow + grace, sensor_flow + grace
        if "estimator" not in args.elsewhere:
            restartable = []
            if args.estimator_restarts:  # a restarted estimator resumes from its last checkpoint
                checkpoint_dir = tempfile.mkdtemp(prefix="zslam-checkpoints-")
                restartable = ["--checkpoint-dir", checkpoint_dir, "--checkpoint-dir-owner", str(os.getpid()),
                               "--checkpoint-every", str(args.checkpoint_every)]
            nodes["estimator"] = Node("estimator", node_argv("estimator", args, endpoint_args,
                                                             scen + estimator_args + restartable), env)
        if "sensor" not in args.elsewhere:
            nodes["sensor"] = Node("sensor", node_argv("sensor", args, endpoint_args, scen + sensor_flow), env)
        if args.view:
            rrd = ["--rrd", args.rrd or str(out.with_suffix(".rrd"))] if (args.rrd or not _display()) else []
            nodes["viewer"] = Node("viewer", node_argv("viewer", args, endpoint_args, scen + rrd), env)
        # the sim starts up alongside the others and publishes once they are all alive
        waits = sum((["--wait-for", n] for n in (*nodes, *args.elsewhere)), [])
        nodes["sim"] = Node("sim", node_argv("sim", args, endpoint_args, scen + [
            "--rate", str(args.rate), "--duration", str(scenario.duration), *waits, *sim_flow]), env)
        failure = await _wait_alive(nodes, watcher, (*nodes, *args.elsewhere), stop, timeout=args.wait)
        restarts = {"left": args.estimator_restarts}

        def restart(name: str) -> bool:
            """Start a node that died again, resuming (the estimator, within its retries)."""
            if name != "estimator" or "estimator" in args.elsewhere:
                return False
            dead = nodes["estimator"]
            if nodes["recorder"].returncode == 0:  # the log is finished: the summary checks it is complete
                log.warning("node estimator died (exit code %s) after the recorder finished the log: nothing "
                            "to resume", dead.returncode)
                dead.excused = True
                return True
            if restarts["left"] <= 0:
                return False
            restarts["left"] -= 1
            log.warning("node estimator died (exit code %s): restarting it to resume from the recorder (%d "
                        "restart(s) left)", dead.returncode, restarts["left"])
            nodes["estimator"] = Node("estimator", [*dead.argv, *([] if "--resume" in dead.argv else ["--resume"])],
                                      env)
            return True

        if failure is None and not stop.is_set():
            failure = await _monitor(nodes, watcher, stop, progress, scenario, args.rate, restart)
    finally:
        progress.close()
        for name in NODE_ORDER:
            node = nodes.get(name)
            if node is None:
                continue
            if failure is not None or interrupts > 1:
                node.signal(signal.SIGINT)
            rc = await node.stop(grace=30.0 if name == "recorder" else 15.0)
            if rc not in (0, None) and failure is None and not node.signalled and not node.excused:
                failure = f"node {name} failed (exit code {rc})"
        watcher.close()
        session.close()
        if checkpoint_dir:
            shutil.rmtree(checkpoint_dir, ignore_errors=True)
    wall = time.monotonic() - t_start
    problems = _summary(out, wall, keys)
    if failure:
        raise ZslamError(failure)
    if interrupts:
        return 130
    if problems:
        raise ZslamError(f"the log is incomplete ({out}): " + "; ".join(problems))
    return 0


def _flow_args(consumers: dict[str, list[str]]) -> list[str]:
    return sum((["--flow", f"{node}={','.join(keys)}"] for node, keys in consumers.items()), [])


def _display() -> bool:
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"))


async def _wait_alive(nodes, watcher, names, stop, timeout) -> str | None:
    deadline = time.monotonic() + timeout
    while not all(n in watcher.alive for n in names):
        for n in names:
            rc = nodes[n].returncode if n in nodes else None  # a node elsewhere: only its liveliness
            if rc is not None:
                return f"node {n} exited during start-up (exit code {rc})"
        if stop.is_set():
            return None
        if time.monotonic() > deadline:
            missing = [n for n in names if n not in watcher.alive]
            return f"nodes did not come up within {timeout:.0f} s: {', '.join(missing)}"
        await asyncio.sleep(0.02)
    return None


async def _monitor(nodes, watcher, stop, progress, scenario, rate, restart=lambda name: False) -> str | None:
    """Watch the run; returns a failure message or None when every node finished cleanly."""
    budget = (scenario.duration / rate if rate > 0 else scenario.duration) + 60.0
    deadline = time.monotonic() + budget
    sim_stopped = False
    while True:
        if stop.is_set() and not sim_stopped:
            # the sim ends its streams where it stopped; the others finish from its end markers,
            # and whatever has not within the grace is stopped in order by the caller
            nodes["sim"].signal(signal.SIGINT)
            sim_stopped = True
            deadline = min(deadline, time.monotonic() + INTERRUPT_GRACE_S)
        for name in NODE_ORDER:
            node = nodes.get(name)
            rc = node.returncode if node else None
            if rc is not None and rc != 0 and not node.signalled and not node.excused:
                if restart(name):
                    continue
                return f"node {name} died (exit code {rc}); stopped the others"
        if all(n.returncode is not None for n in nodes.values()):
            return None
        if time.monotonic() > deadline:
            return None if sim_stopped else f"run did not finish within {budget:.0f} s"
        est = watcher.last_estimate
        extra = f"landmarks {est.landmark_count}" if est else ""
        progress.update(watcher.last_truth_ns / 1e9, extra)
        await asyncio.sleep(0.05)


def _summary(out: pathlib.Path, wall: float, keys: Keys) -> list[str]:
    """The closing summary, read back from the log in one streaming pass; returns what is
    incomplete."""
    if not out.exists():
        print(f"no log written ({out})")
        return [f"no log written ({out})"]
    reader = LogReader(out)
    check = LogCheck(keys, EXPECTED_EOS)
    counts: dict[str, int] = {}
    truth: dict[int, bytes] = {}
    last: dict[str, bytes] = {}  # the last estimate/pose, estimate/map and truth/landmarks
    for topic, stamp, seq, data in reader.messages():
        counts[topic] = counts.get(topic, 0) + 1
        check.add(topic, seq, data)
        if topic == keys.truth_pose:
            truth[stamp] = data
        elif topic in (keys.estimate_pose, keys.estimate_map, keys.truth_landmarks):
            last[topic] = data
    contents = reader.contents
    sim_s = max(truth, default=0) / 1e9
    print(f"log: {out}{'' if contents.complete else ' (' + contents.damage + ')'}")
    print(f"sim time {sim_s:.1f} s in {wall:.1f} s wall ({sim_s / wall if wall else 0:.1f}x real time)")
    print("messages per key:")
    for topic in sorted(counts):
        print(f"  {topic:<32} {counts[topic]}")
    with contextlib.suppress(SchemaError):
        est = decode(PoseEstimate, last[keys.estimate_pose]) if keys.estimate_pose in last else None
        if est is not None and est.stamp_ns in truth:
            t = decode(Pose2D, truth[est.stamp_ns])
            err = math.hypot(est.x - t.x, est.y - t.y)
            dth = math.remainder(est.theta - t.theta, 2 * math.pi)
            print(f"final pose error: {err:.3f} m, {math.degrees(dth):+.2f} deg")
        if keys.estimate_map in last:
            layout = decode(LandmarkLayout, last[keys.truth_landmarks]) if keys.truth_landmarks in last else None
            true_n = len(layout.landmarks) if layout else "?"
            print(f"landmarks mapped: {len(decode(MapEstimate, last[keys.estimate_map]).landmarks)} (true: {true_n})")
    problems = check.problems()
    if not contents.complete:
        problems.insert(0, contents.damage)
    print("complete: every stream gap-free, every input accounted for" if not problems
          else f"INCOMPLETE: {'; '.join(problems)}")
    return problems


def add_arguments(parser) -> None:
    parser.description = ("Start router, recorder, estimator, sensor and sim as separate processes; stop them in "
                          "order; print a summary read back from the log. Exits non-zero naming a node that failed, "
                          "or what the log lacks.")
    parser.add_argument("scenario", nargs="?", default=None, help="scenario file or name (default: default)")
    parser.add_argument("--duration", type=float, help="sim seconds to run (default: the scenario's)")
    parser.add_argument("--rate", type=float, default=1.0, help="sim time per real time; 0 = as fast as possible")
    parser.add_argument("--out", help="MCAP file to write (default: logs/<UTC timestamp>.mcap)")
    parser.add_argument("--view", action="store_true", help="also stream the run live to Rerun (viz extra)")
    parser.add_argument("--rrd", help="with --view: save the live recording here instead of spawning the viewer")
    parser.add_argument("--no-foxglove", action="store_true",
                        help="do not add the trajectory/map channels in Foxglove's schemas to the log")
    parser.add_argument("--elsewhere", action="append", default=[], choices=["estimator", "sensor"],
                        help="a node started on another host (zslam node NAME --connect EP --scenario S): not "
                             "started here; the run waits for it to come up (repeatable)")
    parser.add_argument("--checkpoint-every", type=int, default=1000, metavar="N",
                        help="a restartable estimator saves its state every N inputs (default 1000); a "
                             "restarted one resumes from there instead of from the start")
    parser.add_argument("--estimator-restarts", type=int, default=3, metavar="N",
                        help="restart an estimator that dies up to N times; each resumes from the recorder's "
                             "inputs, so the log's estimates equal an uninterrupted run (default 3, 0: never)")
    parser.add_argument("--wait", type=float, default=60.0,
                        help="seconds to wait for every node to come up (default 60)")
    common.add_estimator_arguments(parser)
    add_zenoh_arguments(parser)


def run(args) -> int:
    return asyncio.run(launch(args))
