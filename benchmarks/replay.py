"""Replay throughput on the default scenario: input events per second, in-process and over Zenoh.

Usage: python benchmarks/replay.py --json
"""

import argparse
import asyncio
import json
import pathlib
import sys
import tempfile

sys.path.insert(0, str(pathlib.Path(__file__).resolve().parents[1]))

from nodes.common import load  # noqa: E402
from nodes.diff import compare  # noqa: E402
from nodes.mcaplog import McapRecorder  # noqa: E402
from nodes.replay import ReplayInputs, replay_in_process, replay_zenoh  # noqa: E402
from schemas import Keys  # noqa: E402
from tests.helpers import generate_inputs, run_estimator  # noqa: E402


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--json", action="store_true", help="print one JSON object (default)")
    ap.add_argument("--scenario", default="default")
    ap.parse_args()
    _, scenario, text = load("default")
    keys = Keys("bench_replay")
    inputs = [(k, d) for k, d in generate_inputs(scenario, keys) if k in (keys.odom, keys.scan)]
    _, outputs = run_estimator(scenario, keys, inputs, eos=False)
    with tempfile.TemporaryDirectory() as tmp:
        src = pathlib.Path(tmp) / "src.mcap"
        rec = McapRecorder(src, keys, {"scenario_toml": text})
        for k, d in inputs + outputs:
            rec.write(k, d)
        rec.finish()
        result = {"scenario": scenario.name, "input_events": len(inputs)}
        best = 0.0
        for _ in range(3):
            r = replay_in_process(ReplayInputs(src), pathlib.Path(tmp) / "ip.mcap")
            best = max(best, r["events"] / r["seconds"])
        result["in_process_events_per_s"] = round(best)
        result["in_process_identical"] = compare(src, pathlib.Path(tmp) / "ip.mcap") is None
        r = asyncio.run(replay_zenoh(ReplayInputs(src), pathlib.Path(tmp) / "z.mcap"))
        result["zenoh_events_per_s"] = round(r["events"] / r["seconds"])
        result["zenoh_identical"] = compare(src, pathlib.Path(tmp) / "z.mcap") is None
    print(json.dumps(result))


if __name__ == "__main__":
    main()
