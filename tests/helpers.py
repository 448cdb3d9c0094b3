"""Test helpers: the small scenario most tests run, and zslam commands as subprocesses
(in-process runs live in nodes.inprocess, the smoother's simulated runs in slamcore.simulation)."""

import concurrent.futures
import functools
import multiprocessing
import os
import pathlib
import subprocess
import sys

from schemas.scenario import parse_scenario
from slamcore.blas import one_blas_thread
from slamcore.consistency import consistency_run

ROOT = pathlib.Path(__file__).resolve().parents[1]


def zslam(*argv, cwd=ROOT, timeout: float = 120) -> subprocess.CompletedProcess:
    """``zslam ARGV...`` run to its end (killed after ``timeout`` s), its output as text."""
    return subprocess.run([sys.executable, "-m", "zslam", *map(str, argv)], cwd=cwd, capture_output=True, text=True,
                          timeout=timeout)


def consistency_runs(seeds, steps: int, configs: dict, **kw) -> list[dict]:
    """:func:`slamcore.consistency.consistency_run` for each seed, as many at once as there are
    cores, in worker processes that are spawned (never forked from a test process that may hold
    Zenoh's threads) and stopped on return; the results in seed order, the same as one by one."""
    seeds = list(seeds)
    workers = min(len(seeds), os.cpu_count() or 1)
    with concurrent.futures.ProcessPoolExecutor(workers, multiprocessing.get_context("spawn"),
                                                initializer=one_blas_thread) as pool:
        return list(pool.map(functools.partial(consistency_run, steps=steps, configs=configs, **kw), seeds))


def zslam_side_by_side(argvs, timeout: float = 120) -> list[subprocess.CompletedProcess]:
    """Each command line of ``argvs`` run by :func:`zslam` (each killed after ``timeout`` s), as
    many at once as there are cores (their outputs must not share a path); the results in order."""
    with concurrent.futures.ThreadPoolExecutor(max_workers=os.cpu_count() or 1) as pool:
        return list(pool.map(lambda argv: zslam(*argv, timeout=timeout), argvs))

SMALL_SCENARIO = """
name = "small"
seed = 3
duration = 12.0
rate_hz = 10.0
[world.random]
count = 15
area = [-3.0, -3.0, 9.0, 9.0]
min_separation = 1.0
[robot]
commands = [{ duration = 5.0, v = 1.0, omega = 0.0 }, { duration = 2.0, v = 1.0, omega = 0.7853981633974483 }]
"""


def record_run(path, scenario, keys, metadata=None, flush_every: int = 0):
    """A scenario's sim and sensor outputs and a fresh estimator's answers, written as a log at
    ``path`` (a chunk flushed every ``flush_every`` messages, if given); returns (inputs, outputs)."""
    from nodes.inprocess import generate_inputs, run_estimator
    from nodes.mcapwriter import McapRecorder

    inputs = generate_inputs(scenario, keys)
    _, outputs = run_estimator(scenario, keys, inputs)
    rec = McapRecorder(path, keys, metadata)
    for i, (k, d) in enumerate(inputs + outputs):
        rec.write(k, d)
        if flush_every and i % flush_every == 0:
            rec.flush()
    rec.finish()
    return inputs, outputs


def small_scenario(**overrides) -> object:
    """A 12 s run of one 14 s loop past 15 landmarks (``SMALL_SCENARIO``), fields overridden."""
    scenario = parse_scenario(SMALL_SCENARIO)
    for k, v in overrides.items():
        setattr(scenario, k, v)
    return scenario


