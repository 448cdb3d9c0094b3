"""Replay as a user runs it: `zslam launch --rate 0` writes a log, then `zslam replay` (in-process
and over Zenoh) and `zslam diff` against it, on a quiet machine and with two CPU-burning
processes on the cores. Prints input events/s and how many replays were not byte-identical or
exited non-zero (target: 0 under load). ``--long`` adds a 3000 s flat-out launch with the
Foxglove channels on, checked for completeness. The in-process rate is set beside a plain
textbook numpy EKF loop over the same log in the same run (benchmarks/naive_ekf.py).

Usage: python benchmarks/replay.py --json [--duration 300] [--tries 10] [--long]
"""

import argparse
import json
import pathlib
import re
import statistics
import subprocess
import sys
import tempfile
import time

ZSLAM = [sys.executable, "-m", "zslam"]
ROOT = pathlib.Path(__file__).resolve().parents[1]
BURN = "import time\nend = time.monotonic() + 1800\nwhile time.monotonic() < end:\n    pass\n"


def zslam(*argv, timeout=1800):
    return subprocess.run([*ZSLAM, *argv], cwd=ROOT, capture_output=True, text=True, timeout=timeout)


def replays(src: pathlib.Path, tmp: pathlib.Path, tries: int, *extra) -> dict:
    """``tries`` replays of ``src``: events/s (from replay's own report), non-identical, failed."""
    rates, differ, failed, reasons = [], 0, 0, []
    for i in range(tries):
        out = tmp / f"r{i}.mcap"
        res = zslam("replay", str(src), "--out", str(out), *extra)
        if res.returncode != 0:
            failed += 1
            reasons.append(res.stderr.strip().splitlines()[-1] if res.stderr.strip() else f"rc {res.returncode}")
            continue
        m = re.search(r"\(([\d.]+) events/s\)", res.stdout)
        if m:
            rates.append(float(m.group(1)))
        if zslam("diff", str(src), str(out)).returncode != 0:
            differ += 1
    return {"runs": tries, "events_per_s_median": round(statistics.median(rates)) if rates else None,
            "events_per_s_min": round(min(rates)) if rates else None, "non_identical": differ,
            "nonzero_exits": failed, "failures": reasons[:3]}


class Load:
    """Two processes burning a core each, started and stopped by handle."""

    def __enter__(self):
        self.procs = [subprocess.Popen([sys.executable, "-c", BURN]) for _ in range(2)]
        return self

    def __exit__(self, *exc):
        for p in self.procs:
            p.kill()
            p.wait()


def naive(src: pathlib.Path) -> dict:
    """The plain textbook numpy EKF loop (benchmarks/naive_ekf.py) over the same log, median of 3."""
    rates = []
    for _ in range(3):
        res = subprocess.run([sys.executable, "-m", "benchmarks.naive_ekf", str(src)], cwd=ROOT, capture_output=True,
                             text=True, timeout=1800, check=True)
        rates.append(json.loads(res.stdout)["naive_events_per_s"])
    return {"events_per_s": round(statistics.median(rates))}


def launch(out: pathlib.Path, duration: float, *extra) -> dict:
    t0 = time.monotonic()
    res = zslam("launch", "--rate", "0", "--duration", str(duration), "--out", str(out), "--ns", "bench_replay",
                "--listen", "tcp/127.0.0.1:17481", *extra)
    wall = time.monotonic() - t0
    counts = {}
    for line in res.stdout.splitlines():
        parts = line.split()
        if len(parts) == 2 and parts[0].startswith("bench_replay/") and parts[1].isdigit():
            counts[parts[0]] = int(parts[1])
    return {"rc": res.returncode, "wall_s": round(wall, 1), "complete": "complete: every stream" in res.stdout,
            "input_events": counts.get("bench_replay/odom", 0) + counts.get("bench_replay/scan", 0),
            "messages": sum(counts.values()), "error": res.stderr.strip().splitlines()[-1] if res.returncode else ""}


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object (default)")
    ap.add_argument("--duration", type=float, default=300.0, help="sim seconds of the source log")
    ap.add_argument("--tries", type=int, default=10, help="replays over Zenoh under load")
    ap.add_argument("--long", action="store_true", help="also a 3000 s flat-out launch with Foxglove channels")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        tmp = pathlib.Path(tmp)
        src = tmp / "src.mcap"
        result = {"source": launch(src, args.duration)}
        result["in_process"] = replays(src, tmp, 3, "--in-process")
        result["naive_numpy_loop"] = naive(src)
        result["in_process_over_naive"] = round(result["in_process"]["events_per_s_median"]
                                                / result["naive_numpy_loop"]["events_per_s"], 2)
        result["zenoh_quiet"] = replays(src, tmp, 3)
        with Load():
            result["zenoh_loaded"] = replays(src, tmp, args.tries)
            result["in_process_loaded"] = replays(src, tmp, 3, "--in-process")
        if args.long:
            result["long_launch_3000s"] = launch(tmp / "long.mcap", 3000.0)
            result["long_launch_3000s_loaded"] = None
            with Load():
                result["long_launch_3000s_loaded"] = launch(tmp / "long2.mcap", 3000.0)
    print(json.dumps(result))


if __name__ == "__main__":
    main()
