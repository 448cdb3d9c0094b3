"""Test helpers: the small scenario most tests run (in-process runs live in nodes.inprocess,
the smoother's simulated runs in slamcore.simulation)."""



from schemas.scenario import parse_scenario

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


