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


def small_scenario(**overrides) -> object:
    """A 12 s run of one 14 s loop past 15 landmarks (``SMALL_SCENARIO``), fields overridden."""
    scenario = parse_scenario(SMALL_SCENARIO)
    for k, v in overrides.items():
        setattr(scenario, k, v)
    return scenario


