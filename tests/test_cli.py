"""The command line as a newcomer meets it, offline (no Zenoh): listing scenarios, messages on bad
files, warnings on cut-short and damaged logs, the version."""

import json
import pathlib
import subprocess
import sys

import pytest

from schemas import Keys
from tests.helpers import ROOT, SMALL_SCENARIO, record_run, small_scenario, zslam, zslam_side_by_side

KEYS = Keys("c")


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


@pytest.mark.parametrize("text, reason", [
    ("[sensor]\nbearing_std = inf\n", "non-finite number inf at `sensor.bearing_std`"),
    ("[world.random]\ncount = 500\narea = [0.0, 0.0, 1.0, 1.0]\nmin_separation = 1.0\n",
     "world.random: cannot place 500 landmarks 1.0 m apart in (0.0, 0.0, 1.0, 1.0)"),
    ("[world]\nlandmarks = [{ id = 1, x = 0.0, y = 0.0 }, { id = 1, x = 2.0, y = 0.0 }]\n",
     "duplicate landmark id in the scenario's world.landmarks"),
])
def test_a_scenario_no_node_could_run_stops_launch_before_any_node_or_log(tmp_path, text, reason):
    bad = tmp_path / "bad.toml"
    bad.write_text(text)
    res = zslam("launch", str(bad), "--out", str(tmp_path / "run.mcap"), "--listen", "tcp/127.0.0.1:17594")
    assert res.returncode == 2 and res.stderr.strip() == f"zslam: error: {bad}: {reason}"
    assert not (tmp_path / "run.mcap").exists()


def test_an_empty_file_says_it_is_empty(tmp_path):
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    for command in ("info", "eval", "diff"):
        argv = [command, str(empty)] + ([str(empty)] if command == "diff" else [])
        res = zslam(*argv)
        assert res.returncode == 2
        assert res.stderr.strip() == f"zslam: error: {empty} is not a readable MCAP file: the file is empty"


def test_a_log_cut_before_its_first_record_says_so(tmp_path):
    whole = tmp_path / "whole.mcap"
    record_run(whole, small_scenario(), KEYS, flush_every=200)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(whole.read_bytes()[:12])  # the magic and part of the header
    for command in ("info", "eval", "replay"):
        res = zslam(command, str(cut))
        assert res.returncode == 2
        assert res.stderr.strip() == (f"zslam: error: {cut} is not a readable MCAP file: it ends after 12 bytes, "
                                      "before any whole record of its channels or messages")


def test_a_file_that_is_not_mcap_says_so(tmp_path):
    text = tmp_path / "notes.mcap"
    text.write_text("time x y theta\n")
    res = zslam("eval", str(text))
    assert res.returncode == 2
    assert res.stderr.strip() == (f"zslam: error: {text} is not a readable MCAP file: "
                                  "it does not begin with MCAP's magic bytes")


def test_eval_of_a_cut_short_log_says_so_and_scores_what_is_there(tmp_path):
    whole = tmp_path / "whole.mcap"
    record_run(whole, small_scenario(), KEYS, flush_every=200)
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


def _corpus(tmp_path) -> tuple[pathlib.Path, list[pathlib.Path]]:
    """A whole log (many small chunks) and damaged copies: cuts at several points, including
    inside the summary, a bit flip inside each of three chunks, zero length, wrong magic."""
    from mcap.reader import make_reader

    whole = tmp_path / "whole.mcap"
    record_run(whole, small_scenario(), KEYS, {"scenario_toml": SMALL_SCENARIO}, flush_every=150)
    data = whole.read_bytes()
    with open(whole, "rb") as f:
        chunks = make_reader(f).get_summary().chunk_indexes
    damaged = {f"cut{i}": data[: len(data) * i // 4] for i in range(1, 4)}
    damaged["cut_in_summary"] = data[: len(data) - 40]
    for n in (1, len(chunks) - 1):
        flipped = bytearray(data)
        flipped[chunks[n].chunk_start_offset + chunks[n].chunk_length // 2] ^= 0x5A
        damaged[f"flip{n}"] = bytes(flipped)
    damaged["empty"] = b""
    damaged["magic"] = b"NOTMCAP!" + data[8:]
    paths = []
    for name, content in damaged.items():
        paths.append(tmp_path / f"{name}.mcap")
        paths[-1].write_bytes(content)
    return whole, paths


@pytest.mark.slow
def test_damaged_logs_give_one_line_errors_or_what_could_be_read_never_a_traceback(tmp_path):
    """Every command that reads a log, on every damaged copy: exit 0 with a warning naming the
    damage, or exit 2 with one line saying why; never a traceback (exit 1) and never a hang."""
    whole, damaged = _corpus(tmp_path)
    runs = []
    for path in damaged:
        out = tmp_path / path.stem  # each copy's outputs apart: the commands run side by side
        out.mkdir()
        runs += [["info", path], ["eval", path], ["diff", whole, path], ["export-tum", path, "--out-dir", out],
                 ["replay", path, "--in-process", "--out", out / "r.mcap"], ["smooth", path, "--out", out / "s.mcap"],
                 ["plot", path, "--out", out / "p.png"], ["view", path, "--rrd", out / "v.rrd"]]
    for argv, res in zip(runs, zslam_side_by_side(runs)):
        where = f"{' '.join(map(str, argv))}: rc {res.returncode}: {res.stderr[-400:]}"
        assert res.returncode in (0, 1, 2) and "Traceback" not in res.stderr, where
        assert res.returncode != 1 or argv[0] == "diff", where  # diff: 1 means "different"
        if res.returncode == 2:
            lines = [ln for ln in res.stderr.splitlines() if "error" in ln]
            assert len(lines) == 1 and lines[0].startswith("zslam"), where


def test_a_bit_flip_in_one_chunk_costs_that_chunk_only(tmp_path):
    whole, damaged = _corpus(tmp_path)
    flip = next(p for p in damaged if p.name.startswith("flip1"))
    from zslam.logread import read_log

    full, hurt = read_log(whole), read_log(flip)
    assert not hurt.complete and len(hurt.damaged_chunks) == 1
    assert 0 < len(full.messages) - len(hurt.messages) < len(full.messages) / 4  # one chunk's worth
    assert set(hurt.messages) < set(full.messages)  # and nothing else changed
    res = zslam("info", str(flip))
    assert res.returncode == 0 and "damaged (1 chunk(s) unreadable" in res.stdout


def test_certs_writes_a_ca_signed_router_and_node_identity_with_private_keys_kept_private(tmp_path):
    from cryptography import x509
    from cryptography.hazmat.primitives.asymmetric import ec

    res = subprocess.run([sys.executable, "-m", "zslam", "certs", "--out", str(tmp_path), "--name", "10.0.0.7",
                          "--name", "robot.lab"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    ca = x509.load_pem_x509_certificate((tmp_path / "ca.pem").read_bytes())
    router = x509.load_pem_x509_certificate((tmp_path / "router.pem").read_bytes())
    router.verify_directly_issued_by(ca)
    x509.load_pem_x509_certificate((tmp_path / "node.pem").read_bytes()).verify_directly_issued_by(ca)
    san = router.extensions.get_extension_for_class(x509.SubjectAlternativeName).value
    assert set(san.get_values_for_type(x509.DNSName)) == {"localhost", "robot.lab"}
    assert {str(a) for a in san.get_values_for_type(x509.IPAddress)} == {"127.0.0.1", "10.0.0.7"}
    assert not router.extensions.get_extension_for_class(x509.BasicConstraints).value.ca
    for key in ("router-key.pem", "node-key.pem"):
        assert (tmp_path / key).stat().st_mode & 0o077 == 0
    assert not list(tmp_path.glob("ca-key*"))  # nothing more can be signed
    config = json.loads((tmp_path / "zenoh-tls.json5").read_text())["transport"]["link"]["tls"]
    assert config["enable_mtls"] is True and pathlib.Path(config["root_ca_certificate"]).is_absolute()
    assert isinstance(ca.public_key(), ec.EllipticCurvePublicKey)


def test_acl_configs_are_private_per_node_and_a_directory_missing_one_is_a_one_line_error(tmp_path):
    acl = tmp_path / "acl"
    res = subprocess.run([sys.executable, "-m", "zslam", "acl", "--out", str(acl), "--ns", "lab/robot1"], cwd=ROOT,
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr
    users = dict(line.split(":", 1) for line in (acl / "users.txt").read_text().split())
    for name in ("sim", "sensor", "estimator", "recorder", "viewer", "launcher", "client"):
        conf = json.loads((acl / f"{name}.json5").read_text())["transport"]["auth"]["usrpwd"]
        assert conf["user"] == name and conf["password"] == users[name]
    assert len(set(users.values())) == len(users)  # a password per identity
    assert all(p.stat().st_mode & 0o077 == 0 for p in acl.iterdir())
    rules = json.loads((acl / "router.json5").read_text())["access_control"]
    assert rules["default_permission"] == "deny"
    sim_puts = next(r for r in rules["rules"] if r["id"] == "sim puts")["key_exprs"]
    assert "lab/robot1/odom" in sim_puts and not any("estimate" in k for k in sim_puts)
    (acl / "sensor.json5").unlink()
    res = subprocess.run([sys.executable, "-m", "zslam", "launch", "--zenoh-config", str(acl), "--ns", "lab/robot1",
                          "--duration", "1"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "without sensor.json5" in res.stderr and len(res.stderr.strip().splitlines()) == 1
    res = subprocess.run([sys.executable, "-m", "zslam", "launch", "--zenoh-config", str(acl), "--ns", "other"],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "grants nothing in namespace 'other'" in res.stderr
    res = subprocess.run([sys.executable, "-m", "zslam", "acl", "--out", str(tmp_path / "x"), "--ns", "bad/**"],
                         cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and "invalid namespace" in res.stderr


def test_the_example_zenoh_configs_parse_and_the_acl_example_has_the_generators_rules():
    """examples/zenoh: what the README shows; the ACL example must not drift from `zslam acl`."""
    from nodes.runtime import zenoh_config
    from zslam.acl import acl_rules

    examples = ROOT / "examples" / "zenoh"
    for path in [*examples.glob("*.json5"), *(examples / "acl").glob("*.json5")]:
        zenoh_config("client", ["tcp/127.0.0.1:7447"], (), str(path))  # Zenoh's own parser takes it
    router = (examples / "acl" / "router.json5").read_text()
    control = json.loads(router[router.index("{"):])["access_control"]
    rules, subjects, policies = acl_rules("zslam")
    assert (control["rules"], control["subjects"], control["policies"]) == (rules, subjects, policies)
    users = dict(line.split(":", 1) for line in (examples / "acl" / "users.txt").read_text().split())
    for name, password in users.items():
        conf = (examples / "acl" / f"{name}.json5").read_text()
        assert json.loads(conf[conf.index("{"):])["transport"]["auth"]["usrpwd"]["password"] == password


def test_a_node_opens_a_low_latency_link_only_as_a_client_on_zslams_own_config_and_not_for_throughput(tmp_path):
    """The pose's low-latency session: a client node offers it; a peer, a node on the user's own
    Zenoh config, and ``zslam node --throughput`` (what a flat-out replay runs) put every output
    on their one batched session."""
    import argparse

    from nodes.runtime import low_latency_config
    from zslam.node import add_arguments

    parser = argparse.ArgumentParser()
    add_arguments(parser)
    connect = ["tcp/127.0.0.1:7447"]
    conf = low_latency_config("client", connect, parser.parse_args(["estimator"]))
    assert json.loads(conf.get_json("transport/unicast/lowlatency")) is True
    assert json.loads(conf.get_json("connect/endpoints")) == connect
    assert low_latency_config("client", connect, parser.parse_args(["estimator", "--throughput"])) is None
    assert low_latency_config("peer", connect, parser.parse_args(["estimator"])) is None
    own = tmp_path / "zenoh.json5"
    own.write_text("{}")
    assert low_latency_config("client", connect, parser.parse_args(["estimator", "--zenoh-config", str(own)])) is None


def test_a_bad_namespace_endpoint_or_duration_is_refused_before_anything_starts(tmp_path):
    """Each of these was a traceback (Zenoh's ZError for the endpoint and the key expression, the
    keys' ValueError for the namespace, an OverflowError in the sim for a duration past int64
    nanoseconds, the query's ValueError for a timeout of NaN, matplotlib's for a PNG too large or
    a dpi its fonts cannot take), an exit 0 that printed nothing
    (``echo --count 0``) or a replay at a negative rate taken as flat out: now refused where the
    command line or scenario is read, before any session is opened, exit 2."""
    fast = tmp_path / "fast.toml"
    fast.write_text("rate_hz = 3e9\n")
    cases = ((["launch", "--listen", "foo"], "argument --listen: invalid Zenoh endpoint 'foo'"),
             (["get", "--connect", "tcp/"], "argument --connect: invalid Zenoh endpoint 'tcp/'"),
             (["router", "--listen", "7447"], "argument --listen: invalid Zenoh endpoint '7447'"),
             (["replay", str(tmp_path / "x.mcap"), "--ns", "a/*"], "argument --ns: invalid namespace 'a/*'"),
             (["node", "estimator", "--ns", "a//b"], "argument --ns: invalid namespace 'a//b'"),
             (["import", "victoria-park", str(tmp_path), "--out", str(tmp_path / "v.mcap"), "--ns", "x/"],
              "argument --ns: invalid namespace 'x/'"),
             (["launch", "--duration", "1e308"], "zslam: error: --duration must be under 4.612e+09 s"),
             (["node", "sim", "--duration", "inf"], "zslam: error: --duration must be under"),
             (["launch", str(fast)], "rate_hz must be at most 1e9"),
             (["echo", "a//b"], "zslam: error: invalid key expression 'zslam/a//b': empty chunks are forbidden"),
             (["get", "x/**/", "--ns", "n"], "zslam: error: invalid key expression 'n/x/**/'"),
             (["echo", "estimate/pose", "--count", "0"], "zslam: error: --count must be >= 1, got 0"),
             (["get", "--timeout", "nan"], "zslam: error: --timeout must be a positive number of seconds, got nan"),
             (["replay", str(tmp_path / "x.mcap"), "--rate", "-1"], "zslam: error: --rate must be >= 0"),
             (["node", "sim", "--rate", "nan"], "zslam: error: --rate must be >= 0"),
             (["plot", "x.mcap", "--out", "p.png", "--width", "99999999"], "--width must be at most 16384 pixels"),
             (["plot", "x.mcap", "--out", "p.png", "--dpi", "5"], "zslam: error: --dpi must be 10 to 2000, got 5"))
    for (argv, text), res in zip(cases, zslam_side_by_side((argv for argv, _ in cases), timeout=60)):
        assert res.returncode == 2 and "Traceback" not in res.stderr, (argv, res.stderr)
        assert text in res.stderr.strip().splitlines()[-1], (argv, res.stderr)


def test_the_endpoint_check_is_zenohs_own_and_passes_every_transport_it_parses():
    from nodes.support import endpoint_argument

    for good in ("tcp/127.0.0.1:7447", "tcp/[::1]:7447", "tls/localhost:7447", "udp/127.0.0.1:7447",
                 "quic/127.0.0.1:7447", "unixsock-stream//tmp/z.sock", "tcp/127.0.0.1:7447#iface=lo"):
        assert endpoint_argument(good) == good
    for bad in ("", "foo", "tcp", "tcp/"):
        with pytest.raises(Exception, match="invalid Zenoh endpoint"):
            endpoint_argument(bad)


def test_an_output_that_cannot_be_written_is_one_line_before_the_work_and_never_a_hang(tmp_path):
    """An output under a plain file: each command says so in one line, exit 2, before its work.
    The replay over Zenoh used to raise with its session open, and its process never exited;
    launch failed as "node recorder exited during start-up"; smooth, plot, view and calibrate
    failed after their work (calibrate and plot with a traceback)."""
    log = tmp_path / "run.mcap"
    record_run(log, small_scenario(), KEYS, {"scenario_toml": SMALL_SCENARIO})
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    out = blocker / "x.mcap"
    mrclam = ROOT / "tests" / "data" / "mrclam_slice"
    cases = ((["replay", log, "--in-process", "--out", out], out), (["replay", log, "--out", out], out),
             (["smooth", log, "--out", out], out),
             (["export-tum", log, "--out-dir", blocker / "tum"], blocker / "tum" / "estimate.tum"),
             (["launch", "--out", out, "--listen", "tcp/127.0.0.1:1", "--duration", "1"], out),
             (["plot", log, "--out", blocker / "p.png"], blocker / "p.png"),
             (["view", log, "--rrd", blocker / "v.rrd"], blocker / "v.rrd"),
             (["import", "mrclam", mrclam, "--robot", "1", "--out", out], out),
             (["calibrate", "mrclam", mrclam, "--robot", "1", "--out", blocker / "c.toml"], blocker / "c.toml"))
    for (argv, path), res in zip(cases, zslam_side_by_side((argv for argv, _ in cases), timeout=60)):
        assert res.returncode == 2, (argv, res.stderr)
        assert res.stderr.strip() == f"zslam: error: cannot write {path}: {blocker} is not a directory", res.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == ["a-file", "run.mcap"]  # nothing half-written
