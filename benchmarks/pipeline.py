"""End-to-end pipeline figures.

1. Latency from a scan's publication to the estimate that consumed it (p50, p99), through a
   real estimator process behind a loopback router, with 50 landmarks: at 10 Hz (real time) and
   flat out (the fastest sustained rate, back-pressured, lossless).
2. ``zslam launch --rate 0`` on the default scenario: real-time factor, with every count checked.

Beside each paced run, a separate process sleeps 10 ms at a time and records how late it wakes:
the machine's own scheduling delay, the floor under any p99 measured in the same run. After each
paced run the same inputs go, at the same pace, to a relay in place of the estimator (the same
client sessions, low-latency link and reader threads, which republishes each scan as it comes):
the latency of an estimator that takes no time, the two hops' floor under the p50.

Usage: python benchmarks/pipeline.py --json
"""

import argparse
import asyncio
import json
import os
import pathlib
import re
import signal
import subprocess
import sys
import tempfile
import time

import numpy as np

from nodes.inprocess import generate_inputs
from nodes.runtime import Inbox, Publishers, free_tcp_endpoint, open_session, zenoh_config
from schemas import Header, Keys, PoseEstimate, decode
from schemas.scenario import RandomLandmarks
from zslam.common import load
from zslam.info import summarize

ROOT = pathlib.Path(__file__).resolve().parents[1]

WAKE_PROBE = """
import signal, sys, time
signal.signal(signal.SIGINT, signal.default_int_handler)  # a background job starts with SIGINT ignored
late = []
try:
    while True:
        t = time.perf_counter(); time.sleep(0.01); late.append((time.perf_counter() - t - 0.01) * 1e3)
except KeyboardInterrupt:
    late.sort()
    print(late[len(late) // 2], late[int(len(late) * 0.99)], sum(x > 5 for x in late) / len(late))
"""


RELAY = """
import sys, threading, zenoh
from nodes.runtime import Publishers, open_session, zenoh_config
endpoint, ns, queue = sys.argv[1], sys.argv[2], int(sys.argv[3])
inputs = open_session(zenoh_config("client", [endpoint], ()))
small = open_session(zenoh_config("client", [endpoint], (), low_latency=True))
pubs = Publishers(small, express=True)
pubs.get(ns + "/relay", None)
subs = [inputs.declare_subscriber(ns + "/" + k, zenoh.handlers.FifoChannel(queue)) for k in ("odom", "scan")]
token = inputs.liveliness().declare_token(ns + "/alive/relay")


def read(sub, relay):
    try:
        while True:
            data = sub.handler.recv().payload.to_bytes()
            if relay:
                pubs.put_bytes(ns + "/relay", data)
    except zenoh.ZError:  # undeclared: stopping
        return


threads = [threading.Thread(target=read, args=(sub, i == 1), daemon=True) for i, sub in enumerate(subs)]
for t in threads:
    t.start()
sys.stdin.read()  # until the benchmark closes the pipe
token.undeclare()
for sub in subs:
    sub.undeclare()
for t in threads:
    t.join()
pubs.undeclare()
small.close()
inputs.close()
"""


def start_wake_probe() -> subprocess.Popen:
    """A process measuring how late this machine wakes a sleeper (stop it with stop_wake_probe)."""
    return subprocess.Popen([sys.executable, "-c", WAKE_PROBE], stdout=subprocess.PIPE, text=True)


def stop_wake_probe(probe: subprocess.Popen) -> dict:
    probe.send_signal(signal.SIGINT)
    try:
        out = probe.communicate(timeout=10)[0]
    except subprocess.TimeoutExpired:
        probe.kill()
        probe.wait()
        raise RuntimeError("the wake-up probe did not stop on SIGINT") from None
    p50, p99, over5 = map(float, out.split())
    return {"os_wake_late_p50_ms": round(p50, 3), "os_wake_late_p99_ms": round(p99, 3),
            "os_wakes_over_5ms_late": round(over5, 4)}


async def latency(scenario, rate: float, ns: str, express: bool, relay: bool = False) -> dict:
    """Scan-to-estimate latency through an estimator process, or (``relay``) through the relay."""
    keys = Keys(ns)
    inputs = [(k, d) for k, d in generate_inputs(scenario, keys) if k in (keys.odom, keys.scan)]
    # a robot's order: the odometry up to a stamp, then the scan taken at that stamp
    inputs.sort(key=lambda kd: (json.loads(kd[1])["stamp_ns"], kd[0] == keys.scan))
    endpoint = free_tcp_endpoint()
    session = await asyncio.to_thread(open_session, zenoh_config("router", (), [endpoint], low_latency=True))
    loop = asyncio.get_running_loop()
    Inbox(loop)
    received: dict[int, float] = {}

    def on_estimate(sample):
        t = time.perf_counter()
        est = decode(PoseEstimate, sample.payload.to_bytes())
        received.setdefault(est.input_seq.scan, t)

    def on_relayed(sample):
        t = time.perf_counter()
        received.setdefault(decode(Header, sample.payload.to_bytes()).seq, t)

    sub = (session.declare_subscriber(ns + "/relay", on_relayed) if relay
           else session.declare_subscriber(keys.estimate_pose, on_estimate))
    pubs = Publishers(session, express=express)
    if relay:
        queue = str(scenario.estimator.limits.input_queue)  # the estimator's input queue per stream
        proc = subprocess.Popen([sys.executable, "-c", RELAY, endpoint, ns, queue], cwd=ROOT, stdin=subprocess.PIPE)
    else:
        proc = subprocess.Popen([sys.executable, "-m", "zslam", "node", "estimator", "--ns", ns, "--connect",
                                 endpoint, *(["--express"] if express else [])],
                                cwd=ROOT, env={**os.environ, "OPENBLAS_NUM_THREADS": "1"}, stderr=subprocess.DEVNULL)
    sent: dict[int, float] = {}
    probe = start_wake_probe() if rate > 0 and not relay else None
    try:
        await pubs.wait_matching([keys.odom, keys.scan], timeout=60)
        # the estimator declares its liveliness once its own publishers have routes to us, the relay once
        # it is subscribed (its publisher gets the half second below)
        node = "relay" if relay else "estimator"
        deadline = time.perf_counter() + 60
        while not list(session.liveliness().get(keys.alive(node), timeout=1.0)):
            if time.perf_counter() > deadline:
                raise RuntimeError(f"{node} did not come up")
        await asyncio.sleep(0.5)
        t0 = time.perf_counter()
        dt = 1.0 / scenario.rate_hz
        for _i, (key, data) in enumerate(inputs):
            if key == keys.scan:
                seq = json.loads(data)["seq"]
                sent[seq] = time.perf_counter()
            pubs.put_bytes(key, data)
            if rate > 0 and key == keys.scan:
                delay = t0 + (seq + 1) * dt / rate - time.perf_counter()
                if delay > 0:
                    await asyncio.sleep(delay)
        deadline = time.perf_counter() + 30
        last_scan = max(sent)
        while last_scan not in received and time.perf_counter() < deadline:
            await asyncio.sleep(0.01)
        total = time.perf_counter() - t0
    finally:
        if relay:
            proc.stdin.close()
            try:
                proc.wait(timeout=10)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
        else:
            proc.terminate()
            proc.wait()
        try:
            baseline = stop_wake_probe(probe) if probe else {}
        finally:
            sub.undeclare()
            pubs.undeclare()
            session.close()
    lat = np.array([(received[s] - sent[s]) * 1e3 for s in sent if s in received])
    if relay:
        return {"relay_latency_p50_ms": round(float(np.percentile(lat, 50)), 3),
                "relay_latency_p99_ms": round(float(np.percentile(lat, 99)), 3), "relay_lost": len(sent) - len(lat)}
    return {"rate_x_realtime": rate if rate else "flat out", "express": express, "scans": len(sent),
            "estimates_for_scans": len(lat),
            "latency_p50_ms": round(float(np.percentile(lat, 50)), 3),
            "latency_p99_ms": round(float(np.percentile(lat, 99)), 3),
            "input_events_per_s": round(len(inputs) / total),  # until the last estimate arrived
            "lost": len(sent) - len(lat), "lost_seqs": sorted(set(sent) - set(received))[:10], **baseline}


def launch_rate0() -> dict:
    with tempfile.TemporaryDirectory() as tmp:
        out = pathlib.Path(tmp) / "run.mcap"
        t0 = time.perf_counter()
        res = subprocess.run([sys.executable, "-m", "zslam", "launch", "--rate", "0", "--out", str(out), "--ns",
                              "bench_launch", "--listen", free_tcp_endpoint()], cwd=ROOT, capture_output=True,
                             text=True, timeout=600)
        wall = time.perf_counter() - t0
        if res.returncode != 0:
            return {"error": res.stderr.strip().splitlines()[-1]}
        factor = float(re.search(r"\(([\d.]+)x real time\)", res.stdout).group(1))
        c = {k.split("/", 1)[1]: v["count"] for k, v in summarize(out)["channels"].items()}
        _, scenario, _ = load("default")
        ticks = int(round(scenario.duration * scenario.rate_hz))
        complete = (c["odom"] == ticks and c["scan"] == ticks + 1 and c["estimate/pose"] == 2 * ticks + 1
                    and c["estimate/stats"] == ticks + 1)
        return {"scenario": "default", "sim_s": scenario.duration, "real_time_factor": factor,
                "wall_s_including_startup": round(wall, 2), "counts": c, "nothing_lost": complete}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print JSON lines (default)")
    ap.add_argument("--seconds", type=float, default=30.0, help="sim seconds of the latency runs")
    ap.add_argument("--rates", type=float, nargs="+", default=[1.0, 10.0, 30.0, 100.0, 0.0],
                    help="rates (x real time) of the latency runs; 0 = flat out")
    ap.add_argument("--no-launch", action="store_true", help="skip the launch --rate 0 run")
    args = ap.parse_args()
    _, scenario, _ = load("default")
    scenario.duration = args.seconds
    scenario.world.random = RandomLandmarks(count=50, area=(-4.0, -4.0, 17.0, 17.0), min_separation=1.2)
    for rate in args.rates:
        scenario.duration = args.seconds * max(1.0, min(rate, 30.0)) if rate else args.seconds * 30
        r = asyncio.run(latency(scenario, rate, f"bench_lat{int(rate)}", express=rate == 1.0))
        if rate > 0:  # the floor: the same inputs at the same pace through a relay that takes no time
            r.update(asyncio.run(latency(scenario, rate, f"bench_relay{int(rate)}", express=rate == 1.0, relay=True)))
        print(json.dumps({"benchmark": "scan_to_estimate_latency", "landmarks": 50, **r}), flush=True)
    if not args.no_launch:
        print(json.dumps({"benchmark": "launch_rate_0", **launch_rate0()}), flush=True)


if __name__ == "__main__":
    main()
