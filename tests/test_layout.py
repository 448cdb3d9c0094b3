"""The layout's rules, checked on the source: imports go one way (slamcore <- schemas <- nodes <-
zslam), slamcore stays pure, and the command line is the only way in for users."""

import ast
import pathlib

ROOT = pathlib.Path(__file__).resolve().parents[1]
LAYERS = ["slamcore", "schemas", "nodes", "zslam"]
IMPURE = {"zenoh", "mcap", "asyncio", "socket", "threading", "time", "os", "pathlib", "subprocess", "random"}


def imports(path: pathlib.Path) -> set[str]:
    """Top-level names of every module ``path`` imports (function-level imports included)."""
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name.split(".")[0] for a in node.names}
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            out.add(node.module.split(".")[0])
    return out


def test_imports_go_one_way():
    wrong = []
    for rank, layer in enumerate(LAYERS):
        for path in sorted((ROOT / layer).glob("*.py")):
            for name in imports(path) & set(LAYERS):
                if LAYERS.index(name) > rank:
                    wrong.append(f"{path.relative_to(ROOT)} imports {name}")
    assert wrong == []


def test_slamcore_has_no_io_clocks_or_transport():
    wrong = {str(p.relative_to(ROOT)): sorted(imports(p) & IMPURE) for p in (ROOT / "slamcore").glob("*.py")}
    assert {k: v for k, v in wrong.items() if v} == {}


def test_the_checks_see_a_violation(tmp_path):
    bad = tmp_path / "bad.py"
    bad.write_text("def f():\n    from zslam.cli import main\n    import time\n")
    assert imports(bad) == {"zslam", "time"}


def test_offline_commands_do_not_load_zenoh():
    """info, diff, eval, import, smooth, replay --in-process, plot and the CLI itself start
    without Zenoh (it is only for the live pipeline)."""
    import subprocess
    import sys

    code = ("import sys\n"
            "import zslam.cli, zslam.info, zslam.diff, zslam.evaluate, zslam.importers, zslam.smooth, "
            "zslam.replay, zslam.plot, nodes.estimator\n"
            "print('zenoh' in sys.modules)")
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "False"
