"""Small helpers shared by the commands: scenario lookup, run metadata, progress display."""

import argparse
import importlib.metadata
import json
import math
import os
import pathlib
import sys

from schemas.errors import ZslamError
from schemas.scenario import (
    ASSOCIATIONS,
    ESTIMATOR_OVERRIDES,
    METHODS,
    ScenarioError,
    duration_problem,
    load_scenario,
)

REPO_SCENARIOS = pathlib.Path(__file__).resolve().parents[1] / "scenarios"


def resolve_scenario(name: str | None) -> pathlib.Path:
    """A scenario path: an existing file, or a name in ./scenarios or the project's scenarios/."""
    if name is None:
        name = "default"
    p = pathlib.Path(name)
    if p.is_file():
        return p
    for base in (pathlib.Path.cwd() / "scenarios", REPO_SCENARIOS):
        for cand in (base / name, base / f"{name}.toml"):
            if cand.is_file():
                return cand
    raise ScenarioError(f"no scenario file {name!r} (looked in ./scenarios and {REPO_SCENARIOS})")


def list_scenarios() -> list[tuple[str, pathlib.Path, str]]:
    """(name, path, first comment line) of every scenario findable by name, ./scenarios first."""
    out, seen = [], set()
    for base in (pathlib.Path.cwd() / "scenarios", REPO_SCENARIOS):
        for path in sorted(base.glob("*.toml")):
            if path.stem in seen:
                continue
            seen.add(path.stem)
            first = next((ln.lstrip("# ").strip() for ln in path.read_text().splitlines() if ln.startswith("#")), "")
            out.append((path.stem, path, first))
    return out


def load(name: str | None):
    path = resolve_scenario(name)
    scenario, text = load_scenario(path)
    return path, scenario, text


def versions() -> dict[str, str]:
    out = {}
    for dist in ("zslam", "eclipse-zenoh", "mcap", "msgspec", "numpy", "scipy"):
        try:
            out[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            out[dist] = "not installed"
    return out


def run_metadata(scenario, scenario_text: str, command_line: str, ns: str,
                 estimator_overrides: dict | None = None) -> dict[str, str]:
    """A log's ``zslam`` metadata. ``estimator_overrides`` (settings the command line changed
    over the scenario text's, e.g. ``--method``) are stored beside the text, so a replay of the
    log runs the estimator that made it."""
    meta = {
        "scenario": scenario.name,
        "scenario_toml": scenario_text,
        "seed": str(scenario.seed),
        "namespace": ns,
        "versions": json.dumps(versions(), sort_keys=True),
        "command_line": command_line,
    }
    if estimator_overrides:
        meta["estimator_overrides"] = json.dumps(estimator_overrides, sort_keys=True)
    return meta


def add_estimator_arguments(parser) -> None:
    """--method, --particles, --association and --reanchor-on-repair: the estimator settings a command
    line may override."""
    parser.add_argument("--method", choices=METHODS,
                        help="estimator: ekf (the seed's), fej (FEJ-EKF), oc (observability-constrained EKF), "
                             "riekf (right-invariant EKF) or fastslam2 (default: the scenario's)")
    parser.add_argument("--particles", type=int, help="fastslam2: particle count (default: the scenario's)")
    parser.add_argument("--association", choices=ASSOCIATIONS,
                        help="estimator's data association (default: the scenario's)")
    parser.add_argument("--reanchor-on-repair", action=argparse.BooleanOptionalAction, default=None,
                        help="estimator (known association, ekf/fej/oc/riekf): after a scan that re-mapped a "
                             "landmark or relocalised the robot, take the smoother's answer over every input so "
                             "far, or not (estimator.reanchor_on_repair; default: the scenario's)")


def estimator_overrides(args) -> dict:
    """The estimator settings given on the command line (see :func:`add_estimator_arguments`)."""
    return {k: getattr(args, k) for k in ESTIMATOR_OVERRIDES if getattr(args, k, None) is not None}


def override_argv(overrides: dict) -> list[str]:
    """The node command-line flags that carry ``overrides``."""
    argv = []
    for k, v in sorted(overrides.items()):
        flag = "--" + k.replace("_", "-")
        if isinstance(v, bool):  # a switch: --reanchor-on-repair, --no-reanchor-on-repair
            argv.append(flag if v else "--no-" + flag[2:])
        else:
            argv += [flag, str(v)]
    return argv


class Progress:
    """A one-line progress display on a terminal; silent when output is piped."""

    def __init__(self, label: str, total: float, unit: str = ""):
        self.enabled = sys.stderr.isatty()
        self.label, self.total, self.unit = label, total, unit
        self._last = ""

    def update(self, done: float, extra: str = "") -> None:
        if not self.enabled:
            return
        if self.total:
            bar = "#" * int(min(1.0, done / self.total) * 30)
            line = f"\r{self.label} [{bar:<30}] {done:.1f}/{self.total:.1f}{self.unit} {extra}"
        else:  # unknown total: a running count
            line = f"\r{self.label} {done:.0f}{self.unit} {extra}"
        if line != self._last:
            sys.stderr.write(line[:200])
            sys.stderr.flush()
            self._last = line

    def close(self) -> None:
        """End the line (once; closing again does nothing)."""
        if self.enabled and self._last:
            sys.stderr.write("\n")
            sys.stderr.flush()
        self._last = ""


def require_viz(module: str, package: str, command: str) -> None:
    """Refuse, in one line, a command whose optional dependency (the viz extra) is missing."""
    try:
        importlib.import_module(module)
    except ImportError:
        raise ZslamError(f"zslam {command} needs {package}: pip install 'zslam[viz]'") from None


def zenoh_config_of(given: str, who: str) -> str:
    """The Zenoh config file of one process: ``given`` itself, or with a directory of per-process
    configs (``zslam acl``), ``<who>.json5`` in it (``router`` for the embedded router)."""
    path = pathlib.Path(given)
    if not path.is_dir():
        return given
    mine = path / f"{who}.json5"
    if not mine.is_file():
        raise ZslamError(f"--zenoh-config {given} is a directory without {mine.name} (zslam acl writes one per node)")
    return str(mine)


def write_file(path: pathlib.Path, data: bytes, private: bool = False) -> None:
    """Write ``data`` to ``path``; ``private``: created readable by its owner only (keys, passwords)."""
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600 if private else 0o644)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def override_duration(scenario, duration: float | None) -> None:
    """``--duration`` (launch, the sim node): the scenario's duration replaced, checked as the
    file's own is (None: keep it)."""
    if duration is not None:
        if problem := duration_problem(duration):
            raise ZslamError(f"--{problem}")
        scenario.duration = duration


def check_seconds(option: str, value: float) -> None:
    """A time option (``--wait``, ``--timeout``): a finite number of seconds > 0."""
    if not (value > 0 and math.isfinite(value)):
        raise ZslamError(f"--{option} must be a positive number of seconds, got {value}")


def check_rate(rate: float) -> None:
    """``--rate`` as launch, replay and the sim take it: a finite number >= 0 (0: as fast as possible)."""
    if not (rate >= 0 and math.isfinite(rate)):
        raise ZslamError("--rate must be >= 0 (0: as fast as possible)")
