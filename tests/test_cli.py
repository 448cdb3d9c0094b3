"""The command line as a newcomer meets it, offline (no Zenoh): listing scenarios, messages on bad
files, warnings on cut-short logs, the version."""

import pathlib
import subprocess
import sys

from nodes.inprocess import generate_inputs, run_estimator
from nodes.mcapwriter import McapRecorder
from schemas import Keys
from tests.helpers import small_scenario

ROOT = pathlib.Path(__file__).resolve().parents[1]
KEYS = Keys("c")


def zslam(*argv, cwd=ROOT):
    return subprocess.run([sys.executable, "-m", "zslam", *argv], cwd=cwd, capture_output=True, text=True,
                          timeout=120)


def test_scenarios_lists_what_launch_can_run_by_name(tmp_path):
    res = zslam("scenarios")
    assert res.returncode == 0, res.stderr
    names = [line.split()[0] for line in res.stdout.splitlines()]
    assert names == sorted(p.stem for p in (ROOT / "scenarios").glob("*.toml"))
    mine = tmp_path / "scenarios"
    mine.mkdir()
    (mine / "mine.toml").write_text("# my own run\nname = 'mine'\n")
    res = zslam("scenarios", cwd=tmp_path)  # ./scenarios is searched first, as launch does
    assert res.stdout.splitlines()[0].split()[:4] == ["mine", "my", "own", "run"], res.stdout


def test_version_and_help_name_every_command():
    assert zslam("--version").stdout.startswith("zslam ")
    text = zslam("--help").stdout
    for command in ("launch", "replay", "diff", "get", "scenarios", "smooth", "eval", "plot", "info"):
        assert f"\n    {command} " in text, command


def test_an_empty_file_says_it_is_empty(tmp_path):
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    for command in ("info", "eval", "diff"):
        argv = [command, str(empty)] + ([str(empty)] if command == "diff" else [])
        res = zslam(*argv)
        assert res.returncode == 2
        assert res.stderr.strip() == f"zslam: error: {empty} is not a readable MCAP file: the file is empty"


def test_eval_of_a_cut_short_log_says_so_and_scores_what_is_there(tmp_path):
    scenario = small_scenario()
    inputs = generate_inputs(scenario, KEYS)
    _, outputs = run_estimator(scenario, KEYS, inputs)
    whole = tmp_path / "whole.mcap"
    rec = McapRecorder(whole, KEYS)
    for i, (k, d) in enumerate(inputs + outputs):
        rec.write(k, d)
        if i % 200 == 0:
            rec.flush()
    rec.finish()
    cut = tmp_path / "cut.mcap"
    data = whole.read_bytes()
    cut.write_bytes(data[: len(data) * 2 // 3])
    res = zslam("eval", str(cut), "--json")
    assert res.returncode == 0, res.stderr
    assert "was cut short" in res.stderr and '"ate_aligned_rmse_m"' in res.stdout
    assert "was cut short" not in zslam("eval", str(whole), "--json").stderr


def test_a_missing_viz_extra_is_one_line_that_says_how_to_install_it():
    import pytest

    from schemas.errors import ZslamError
    from zslam.common import require_viz

    with pytest.raises(ZslamError, match=r"^zslam view needs rerun-sdk: pip install 'zslam\[viz\]'$"):
        require_viz("no_such_module_here", "rerun-sdk", "view")
    require_viz("json", "json", "view")  # present: no error
