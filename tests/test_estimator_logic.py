"""The estimator's pure logic driven without Zenoh: accuracy, determinism, bad input, end of stream."""

import math
import pathlib

import msgspec
import numpy as np
import pytest

from nodes.estimator import EstimatorLogic
from nodes.inprocess import generate_inputs, run_estimator
from schemas import (
    EndOfStream,
    FilterStats,
    Header,
    Keys,
    MapEstimate,
    Odometry,
    Pose2D,
    PoseEstimate,
    RangeBearing,
    RangeBearingScan,
    decode,
    encode,
)
from schemas.scenario import METHODS, parse_scenario
from slamcore import EkfSlam
from tests.helpers import small_scenario

KEYS = Keys("t")
CLUTTER = pathlib.Path(__file__).resolve().parents[1] / "scenarios" / "clutter.toml"


def last(outputs, key, kind):
    return decode(kind, [d for k, d in outputs if k == key][-1])


def test_estimates_track_the_truth_and_map_every_landmark():
    scenario = small_scenario()
    inputs = generate_inputs(scenario, KEYS)
    logic, out = run_estimator(scenario, KEYS, inputs)
    truth = [decode(Pose2D, d) for k, d in inputs if k == KEYS.truth_pose][-1]
    est = last(out, KEYS.estimate_pose, PoseEstimate)
    assert est.stamp_ns == truth.stamp_ns
    assert math.hypot(est.x - truth.x, est.y - truth.y) < 0.3
    n_odom = sum(k == KEYS.odom for k, _ in inputs)
    n_scan = sum(k == KEYS.scan for k, _ in inputs)
    assert sum(k == KEYS.estimate_pose for k, _ in out) == n_odom + n_scan
    assert est.input_seq.odom == n_odom - 1 and est.input_seq.scan == n_scan - 1
    m = last(out, KEYS.estimate_map, MapEstimate)
    seen = {lid for k, d in inputs if k == KEYS.scan for lid in
            [o.landmark_id for o in decode(__import__("schemas").RangeBearingScan, d).observations]}
    assert {lm.id for lm in m.landmarks} == seen
    assert logic.drops.total == 0 and logic.finished


def test_output_bytes_do_not_depend_on_arrival_interleaving():
    scenario = small_scenario()
    inputs = [(k, d) for k, d in generate_inputs(scenario, KEYS) if k in (KEYS.odom, KEYS.scan)]
    _, reference = run_estimator(scenario, KEYS, inputs)
    rng = np.random.default_rng(5)
    odom = [x for x in inputs if x[0] == KEYS.odom]
    scan = [x for x in inputs if x[0] == KEYS.scan]
    for _ in range(5):
        i = j = 0
        shuffled = []
        while i < len(odom) or j < len(scan):
            if j >= len(scan) or (i < len(odom) and rng.uniform() < 0.5):
                shuffled.append(odom[i])
                i += 1
            else:
                shuffled.append(scan[j])
                j += 1
        _, out = run_estimator(scenario, KEYS, shuffled)
        assert out == reference


def _merge_odometry_pairs(inputs):
    """Every two odometry messages as one (scans then fall between odometry stamps)."""
    out, pending, seq = [], None, 0
    for key, data in inputs:
        if key != KEYS.odom:
            out.append((key, data))
            continue
        msg = decode(Odometry, data)
        if pending is None:
            pending = msg
            continue
        dt = pending.dt + msg.dt
        v = (pending.v * pending.dt + msg.v * msg.dt) / dt
        out.append((key, encode(Odometry(stamp_ns=msg.stamp_ns, seq=seq, v=v,
                                         omega=(pending.omega * pending.dt + msg.omega * msg.dt) / dt, dt=dt))))
        pending, seq = None, seq + 1
    return out


def test_steps_prepared_ahead_give_the_same_bytes_as_steps_computed_in_turn():
    scenario = small_scenario()
    inputs = [(k, d) for k, d in generate_inputs(scenario, KEYS) if k in (KEYS.odom, KEYS.scan)]
    rng = np.random.default_rng(11)
    merged = _merge_odometry_pairs(inputs)
    odom_first = sorted(merged, key=lambda kd: kd[0] != KEYS.odom)  # all odometry, then all scans
    batches = [merged, odom_first, [merged[i] for i in rng.permutation(len(merged))]]
    used = discarded = 0
    for batch in batches:
        logic, prepared = run_estimator(scenario, KEYS, batch)
        _, in_turn = run_estimator(scenario, KEYS, batch, prepare_ahead=False)
        assert prepared == in_turn
        used, discarded = used + logic.prepared_used, discarded + logic.prepared_discarded
    assert used > 20 and discarded > 20, (used, discarded)  # both paths were taken


@pytest.mark.parametrize("method", METHODS)
def test_bad_inputs_are_counted_and_do_not_change_the_estimates(method):
    scenario = small_scenario()
    scenario.estimator.method = method
    inputs = [(k, d) for k, d in generate_inputs(scenario, KEYS) if k in (KEYS.odom, KEYS.scan)]
    _, reference = run_estimator(scenario, KEYS, inputs)
    garbage = [
        (KEYS.odom, b"\x00\x01garbage"),
        (KEYS.scan, b'{"hello": "world"}'),
        (KEYS.odom, b'{"stamp_ns": 1, "seq": 0, "v": null, "omega": 0, "dt": 0.1}'),  # NaN encoded as null
        (KEYS.scan, b'{"stamp_ns": 1, "seq": 0, "observations": [{"range": NaN, "bearing": 0}]}'),
        (KEYS.odom, b'{"stamp_ns": 1, "seq": 0, "v": 1, "omega": 0, "dt": -1}'),
    ]
    noisy = []
    for n, item in enumerate(inputs):
        noisy.append(item)
        if n % 7 == 3:
            noisy.append(item)  # duplicate
        if n % 11 == 5:
            noisy.append(garbage[n % len(garbage)])
    logic, out = run_estimator(scenario, KEYS, noisy)
    assert out == reference
    assert logic.drops.total == sum(1 for n in range(len(inputs)) if n % 7 == 3) + sum(
        1 for n in range(len(inputs)) if n % 11 == 5)
    causes = " ".join(logic.drops.counts)
    assert "duplicate" in causes and "invalid message" in causes and "malformed JSON" in causes


def test_unknown_ids_under_known_association_are_dropped_and_counted():
    scenario = small_scenario()
    logic = EstimatorLogic(scenario.estimator, KEYS)
    logic.on_input(KEYS.odom, encode(Odometry(stamp_ns=100, seq=0, v=1.0, omega=0.0, dt=0.1)))
    scan = b'{"stamp_ns": 50, "seq": 0, "observations": [{"range": 2.0, "bearing": 0.1, "landmark_id": null}]}'
    out = logic.on_input(KEYS.scan, scan)
    assert any(k == KEYS.estimate_stats for k, _ in out)
    assert any("without landmark id" in c for c in logic.drops.counts)


def test_end_of_stream_that_overtakes_data_waits_for_the_last_message():
    scenario = small_scenario()
    inputs = generate_inputs(scenario, KEYS)
    data = [(k, d) for k, d in inputs if k in (KEYS.odom, KEYS.scan)]
    eos = [(k, d) for k, d in inputs if "/eos/" in k]
    logic = EstimatorLogic(scenario.estimator, KEYS, scenario.robot.initial_pose)
    out = []
    for k, d in data[:-5] + eos:
        out += logic.on_eos(k, d) if "/eos/" in k else logic.on_input(k, d)
    assert not logic.finished
    for k, d in data[-5:]:
        out += logic.on_input(k, d)
    assert logic.finished
    _, reference = run_estimator(scenario, KEYS, inputs)
    assert out == reference


def test_a_stream_silent_past_the_timeout_while_the_other_waits_is_declared_stalled():
    scenario = small_scenario()
    logic = EstimatorLogic(scenario.estimator, KEYS)
    for k in range(1, 4):
        logic.on_input(KEYS.odom, encode(Odometry(stamp_ns=k * 100, seq=k - 1, v=1.0, omega=0.0, dt=0.1)))
    assert logic.processed == 0
    timeout = scenario.estimator.stall_timeout
    assert logic.poll({"odom": 0.0, "scan": timeout - 0.1}) == []
    out = logic.poll({"odom": 0.0, "scan": timeout + 0.1})
    assert logic.processed == 3 and logic.buffer.stalled_streams() == ["scan"]
    assert sum(k == KEYS.estimate_pose for k, _ in out) == 3
    assert any("stalled: scan" in p for p in logic.problems())


def _feed(inputs, order=None, method=None):
    """Inputs (odom, scan, eos) in ``order`` into a fresh estimator; returns (logic, outputs)."""
    scenario = small_scenario()
    scenario.estimator.method = method
    logic = EstimatorLogic(scenario.estimator, KEYS, scenario.robot.initial_pose)
    out = []
    for k, d in (order or inputs):
        out += logic.on_eos(k, d) if "/eos/" in k else logic.on_input(k, d) if k in (KEYS.odom, KEYS.scan) else []
    return logic, out


@pytest.mark.parametrize("method", METHODS)
def test_seq_order_decides_not_arrival_order(method):
    inputs = generate_inputs(small_scenario(), KEYS)
    data = [(k, d) for k, d in inputs if k in (KEYS.odom, KEYS.scan)]
    eos = [(k, d) for k, d in inputs if "/eos/" in k]
    _, reference = _feed(data + eos, method=method)
    rng = np.random.default_rng(5)
    for _ in range(3):
        shuffled = [data[i] for i in rng.permutation(len(data))]  # streams themselves out of seq order
        logic, out = _feed(shuffled + eos, method=method)
        assert out == reference and logic.problems() == [] and logic.drops.total == 0


@pytest.mark.parametrize("method", METHODS)
def test_hostile_inputs_are_refused_for_the_same_reason_in_any_order_and_change_nothing(method):
    inputs = generate_inputs(small_scenario(), KEYS)
    data = [(k, d) for k, d in inputs if k in (KEYS.odom, KEYS.scan)]
    eos = [(k, d) for k, d in inputs if "/eos/" in k]
    odom = [d for k, d in data if k == KEYS.odom]
    hostile = [(KEYS.odom, encode(Odometry(stamp_ns=50, seq=999_999, v=9.0, omega=0.0, dt=0.1))),  # far ahead
               (KEYS.odom, encode(Odometry(stamp_ns=10**15, seq=len(odom) + 5, v=9.0, omega=0.0, dt=0.1))),  # past end
               (KEYS.odom, odom[3]),  # a duplicate
               (KEYS.scan, b'{"stamp_ns": 1, "seq": 1180591620717411303424}'),  # seq beyond any integer type
               (KEYS.scan, b'{"stamp_ns": 1, "seq": -4}'),  # a negative seq
               (KEYS.odom, b'{"stamp_ns": 5, "seq": 4, "v": "fast"}'),  # a real seq, an invalid body
               (KEYS.scan, b'{"stamp_ns": 1, "seq": 0, "observations": [{"range": -1, "bearing": 0}]}'),
               (KEYS.odom, b'not json')]
    n_odom = sum(k == KEYS.odom for k, _ in data)
    _, reference = _feed(data + eos, method=method)
    results = []
    for at in (0, len(data) // 2, len(data)):
        logic, out = _feed(data[:at] + hostile + data[at:] + eos, method=method)
        assert logic.accounting()["odom"]["consumed"] == n_odom
        results.append((out, sorted(logic.drops.counts.items())))
    assert all(out == reference for out, _ in results)
    assert results[0][1] == results[1][1] == results[2][1]
    causes = " ".join(c for c, _ in results[0][1])
    for cause in ("too far ahead", "after the stream's end marker", "duplicate seq", "malformed JSON",
                  "invalid message"):
        assert cause in causes


def test_a_hole_that_holds_back_too_much_is_given_up_and_what_waited_goes_on():
    """A live stream that lost a seq but goes on: once more than ``gap_limit`` later messages
    wait behind the hole, the hole is declared missing and they are consumed in order."""
    logic = EstimatorLogic(small_scenario().estimator, KEYS)
    logic.gap_limit = 10
    for seq in [s for s in range(30) if s != 5]:
        logic.on_input(KEYS.odom, encode(Odometry(stamp_ns=(seq + 1) * 100, seq=seq, v=1.0, omega=0.0, dt=0.1)))
        logic.on_input(KEYS.scan, encode(RangeBearingScan(stamp_ns=(seq + 1) * 100, seq=seq, observations=[])))
    odom = logic.accounting()["odom"]
    assert odom["missing_runs"] == [[5, 5]] and odom["held"] == 0
    assert logic.input_seq["odom"] >= 28  # the stream went on past the hole
    assert "odom: 1 input seq(s) never arrived: 5" in logic.problems()


def test_an_end_marker_announcing_a_huge_seq_ends_loudly_at_once():
    """A forged marker says odom goes on to seq 2**60: once the stream is silent the run ends,
    naming the run of seqs that never came, in work bounded by what arrived."""
    inputs = generate_inputs(small_scenario(), KEYS)
    data = [(k, d) for k, d in inputs if k in (KEYS.odom, KEYS.scan)]
    eos = [(k, d) for k, d in inputs if "/eos/" in k]
    n_odom = sum(k == KEYS.odom for k, _ in data)
    forged = (KEYS.eos("sim"), encode(EndOfStream(stamp_ns=1, seq=9, stream="odom", last_seq=2**60,
                                                  last_stamp_ns=1)))
    logic, _ = _feed([forged] + data + eos)
    assert not logic.finished  # the first marker counts: it waits for the announced seqs
    logic.poll({"odom": logic.cfg.stall_timeout + 1, "scan": 0.0})
    assert logic.finished
    assert logic.problems() == [f"odom: {2**60 - n_odom + 1} input seq(s) never arrived: {n_odom}-{2**60}"]


def test_a_seq_that_never_arrives_is_named_when_the_stream_ends():
    inputs = generate_inputs(small_scenario(), KEYS)
    data = [(k, d) for k, d in inputs if k in (KEYS.odom, KEYS.scan)]
    eos = [(k, d) for k, d in inputs if "/eos/" in k]
    hole = next(i for i, (k, d) in enumerate(data) if k == KEYS.odom and decode(Odometry, d).seq == 40)
    logic, out = _feed(data[:hole] + data[hole + 1:] + eos)
    assert not logic.finished  # the end marker came, but seq 40 did not: it waits for it
    out += logic.poll({"odom": logic.cfg.stall_timeout + 1, "scan": 0.0})  # silence: it is lost
    assert logic.finished
    assert logic.accounting()["odom"]["missing_runs"] == [[40, 40]]
    assert logic.problems() == ["odom: 1 input seq(s) never arrived: 40"]
    assert sum(k == KEYS.estimate_pose for k, _ in out) == len(data) - 1


def test_an_unknown_association_policy_is_refused_not_ignored():
    import pytest

    cfg = small_scenario().estimator
    cfg.association = "magic"
    with pytest.raises(ValueError, match="unknown association policy 'magic'"):
        EstimatorLogic(cfg, KEYS)


def _stationary_sightings(logic, ranges):
    """A robot standing still, sighting landmark 7 straight ahead at each of ``ranges``, to the
    end of the input; returns (outputs, the decoded stats)."""
    out = []
    for k, r in enumerate(ranges):
        out += logic.on_input(KEYS.odom, encode(Odometry(stamp_ns=(k + 1) * 100, seq=k, v=0.0, omega=0.0, dt=0.1)))
        out += logic.on_input(KEYS.scan, encode(RangeBearingScan(
            stamp_ns=(k + 1) * 100, seq=k, observations=[RangeBearing(range=r, bearing=0.0, landmark_id=7)])))
    out += logic.finish()
    return out, [decode(FilterStats, d) for key, d in out if key == KEYS.estimate_stats]


def test_a_numerically_broken_filter_drops_scans_with_a_count_instead_of_crashing():
    logic = EstimatorLogic(small_scenario().estimator, KEYS)
    cov = np.eye(5)
    cov[3, 3] = -5.0  # what divergence leaves behind: a covariance with a negative eigenvalue
    logic.ekf = EkfSlam.from_prior(logic.ekf.config, np.array([0.0, 0.0, 0.0, 3.0, 0.0]), cov, [7])
    out, stats = _stationary_sightings(logic, [2.9] * 3)
    assert logic.processed == 6
    (cause, count), = logic.drops.counts.items()
    assert "not positive definite" in cause and count == 3
    assert [(s.accepted, s.rejected) for s in stats] == [(0, 1)] * 3
    assert sum(key == KEYS.estimate_pose for key, _ in out) == 6


def test_a_landmark_rejected_scans_in_a_row_is_remapped_from_its_next_sighting():
    cfg = small_scenario().estimator
    cfg.remap_after_rejections = 3
    logic = EstimatorLogic(cfg, KEYS)
    # mapped at 3 m, then seen at 2 m from a pose that is certain: the map has it wrong
    _, stats = _stationary_sightings(logic, [3.0] * 5 + [2.0] * 6)
    assert [(s.accepted, s.rejected, s.new_landmarks) for s in stats[5:]] == [
        (0, 1, 0), (0, 1, 0), (0, 1, 0), (0, 0, 1), (1, 0, 0), (1, 0, 0)]
    assert logic.remapped == 1
    assert logic.ekf.landmark(7)[0] == pytest.approx([2.0, 0.0], abs=0.05)


def test_without_remapping_a_misplaced_landmark_stays_rejected():
    cfg = small_scenario().estimator
    cfg.remap_after_rejections = 0
    logic = EstimatorLogic(cfg, KEYS)
    _, stats = _stationary_sightings(logic, [3.0] * 5 + [2.0] * 6)
    assert [s.rejected for s in stats[5:]] == [1] * 6
    assert logic.ekf.landmark(7)[0] == pytest.approx([3.0, 0.0], abs=0.05)


def test_one_rejected_sighting_between_accepted_ones_does_not_remap():
    cfg = small_scenario().estimator
    logic = EstimatorLogic(cfg, KEYS)
    _, stats = _stationary_sightings(logic, [3.0] * 5 + [2.0, 3.0, 2.0, 2.0, 3.0, 2.0, 2.0, 3.0])
    assert logic.remapped == 0 and sum(s.rejected for s in stats) == 5


def _absurd(odom: Odometry, scan: RangeBearingScan) -> list[tuple[str, bytes]]:
    """Well-typed inputs no robot or sensor produces, each with the seq of a real message (so a
    refused one costs that message nothing): the attacks of issue 17."""
    def o(**kw):
        return (KEYS.odom, encode(msgspec.structs.replace(odom, **kw)))

    def s(observations=None, **kw):
        return (KEYS.scan, encode(msgspec.structs.replace(scan, observations=observations or scan.observations, **kw)))

    real = scan.observations[0]
    return [o(v=1e200), o(omega=-1e10), o(dt=1e308), o(v_std=1e200), o(omega_std=1e300), o(v_std=1e-300),
            s(range_std=1e200), s(bearing_std=1e9), s(range_std=1e-200),
            s([RangeBearing(range=1e308, bearing=0.1, landmark_id=999)]),
            s([RangeBearing(range=real.range, bearing=1e6, landmark_id=real.landmark_id)]),
            *(s([RangeBearing(range=real.range, bearing=real.bearing, landmark_id=i)]) for i in (2**63, -1, 10**30)),
            s([RangeBearing(range=real.range, bearing=real.bearing, landmark_id=real.landmark_id,
                            range_std=1e100)]),
            s([real] * 10_001)]


@pytest.mark.parametrize("method", METHODS)
def test_absurd_but_well_typed_inputs_are_refused_and_change_nothing(method):
    inputs = generate_inputs(small_scenario(), KEYS)
    data = [(k, d) for k, d in inputs if k in (KEYS.odom, KEYS.scan)]
    eos = [(k, d) for k, d in inputs if "/eos/" in k]
    _, reference = _feed(data + eos, method=method)
    odom = [decode(Odometry, d) for k, d in data if k == KEYS.odom]
    scans = [decode(RangeBearingScan, d) for k, d in data if k == KEYS.scan]
    at = next(i for i, sc in enumerate(scans) if sc.observations and i > 20)
    absurd = _absurd(odom[at], scans[at])
    where = next(i for i, (k, d) in enumerate(data) if k == KEYS.odom and decode(Odometry, d).seq == odom[at].seq)
    logic, out = _feed(data[:where] + absurd + data[where:] + eos, method=method)
    assert out == reference
    assert logic.drops.counts.get(f"{KEYS.odom}: implausible input") == 6
    assert logic.drops.counts.get(f"{KEYS.scan}: implausible input") == len(absurd) - 6
    assert logic.problems() == []


@pytest.mark.parametrize("method", ["fej", "fastslam2"])
def test_a_sigma_whose_square_underflows_is_refused_before_a_filter_sees_it(method):
    """Unknown association, a scan declaring a range sigma of 1e-200 (its variance is 0.0 in
    floating point; FastSLAM took the log of it): refused as implausible, nothing else changes."""
    scenario = parse_scenario(CLUTTER.read_text().replace("duration = 60.0", "duration = 5.0"))
    scenario.estimator.method = method
    inputs = generate_inputs(scenario, KEYS)
    data = [(k, d) for k, d in inputs if k in (KEYS.odom, KEYS.scan)]
    scans = [i for i, (k, _) in enumerate(data) if k == KEYS.scan]
    at = scans[len(scans) // 2]
    tiny = (KEYS.scan, encode(msgspec.structs.replace(decode(RangeBearingScan, data[at][1]), range_std=1e-200)))
    _, reference = run_estimator(scenario, KEYS, data)
    logic, out = run_estimator(scenario, KEYS, data[:at] + [tiny] + data[at:])
    assert out == reference
    assert logic.drops.counts == {f"{KEYS.scan}: implausible input": 1}


def test_a_stamp_far_ahead_is_refused_and_the_stream_goes_on():
    """A message stamped hours past its stream is refused in seq order (not taken as the new
    watermark, after which every real message would be refused as not increasing)."""
    inputs = generate_inputs(small_scenario(), KEYS)
    data = [(k, d) for k, d in inputs if k in (KEYS.odom, KEYS.scan)]
    eos = [(k, d) for k, d in inputs if "/eos/" in k]
    odom = [(i, decode(Odometry, d)) for i, (k, d) in enumerate(data) if k == KEYS.odom]
    i, victim = odom[30]
    forged = data[:i] + [(KEYS.odom, encode(msgspec.structs.replace(victim, stamp_ns=victim.stamp_ns + 2**62)))]
    logic, _ = _feed(forged + data[i + 1:] + eos)
    assert logic.drops.counts == {f"{KEYS.odom}: stamp too far ahead of its stream": 1}
    assert logic.accounting()["odom"]["consumed"] == len(odom) - 1


@pytest.mark.parametrize("method", ["fej", "fastslam2"])
def test_a_sources_own_refused_message_is_a_drop_that_holds_nothing_up(method):
    """The source's message of a seq is itself implausible, invalid (its header readable) or
    over limits.max_message_bytes, and no other comes: the stream goes on with the next message,
    not after thousands held back or at its end, the seq counts as dropped, not as never arrived,
    and the estimates are those of a run without the message."""
    inputs = generate_inputs(small_scenario(), KEYS)
    data = [(k, d) for k, d in inputs if k in (KEYS.odom, KEYS.scan)]
    eos = [(k, d) for k, d in inputs if "/eos/" in k]
    odom_at = [i for i, (k, _) in enumerate(data) if k == KEYS.odom][30]
    scan_at, big_at = [i for i, (k, _) in enumerate(data) if k == KEYS.scan][50:52]
    victim = decode(Odometry, data[odom_at][1])
    bad_odom = encode(msgspec.structs.replace(victim, v=1e200))  # implausible
    seq = decode(RangeBearingScan, data[scan_at][1]).seq
    bad_scan = b'{"stamp_ns": 1, "seq": %d, "observations": [{"range": null, "bearing": 0}]}' % seq  # invalid
    limit = 4096
    assert max(len(d) for _, d in data) < limit
    big_scan = data[big_at][1] + b" " * limit  # the source's own scan, valid but over the limit
    refused = {odom_at: (KEYS.odom, bad_odom), scan_at: (KEYS.scan, bad_scan), big_at: (KEYS.scan, big_scan)}
    without, reference = _feed([x for i, x in enumerate(data) if i not in refused] + eos, method=method)
    reference += without.end_stream("odom") + without.end_stream("scan")  # their seqs missing, the rest in order
    assert without.accounting()["odom"]["missing"] == 1 and without.accounting()["scan"]["missing"] == 2
    scenario = small_scenario()
    scenario.estimator.method = method
    scenario.estimator.limits.max_message_bytes = limit
    logic = EstimatorLogic(scenario.estimator, KEYS, scenario.robot.initial_pose)
    out = []
    for i, (k, d) in enumerate(data):
        out += logic.on_input(*refused.get(i, (k, d)))
        if i - 1 in refused:  # the message after a refused one: nothing waits behind the refused seq
            assert all(len(sq) == 0 for sq in logic.sequencers.values())
    for k, d in eos:
        out += logic.on_eos(k, d)
    assert out == reference and logic.finished and logic.problems() == []
    acct = logic.accounting()
    assert acct["odom"]["dropped"] == 1 and acct["scan"]["dropped"] == 2
    assert acct["odom"]["missing"] == acct["scan"]["missing"] == 0
    assert sorted(logic.drops.counts) == [f"{KEYS.odom}: implausible input", f"{KEYS.scan}: invalid message",
                                          f"{KEYS.scan}: message too large"]


def test_sightings_of_new_landmarks_beyond_the_limit_are_dropped_and_counted():
    scenario = small_scenario()
    scenario.estimator.limits.max_landmarks = 5
    inputs = generate_inputs(scenario, KEYS)
    logic, out = run_estimator(scenario, KEYS, inputs)
    final = last(out, KEYS.estimate_map, MapEstimate)
    assert len(final.landmarks) == 5
    assert logic.drops.counts[f"{KEYS.scan}: landmark limit reached"] > 0


@pytest.mark.parametrize("method", METHODS)
def test_one_scan_of_ten_thousand_unknown_returns_grows_the_state_only_to_its_limit(method):
    """Unknown association: a scan of 10,000 returns (the most limits allow) would found 10,000
    landmarks; the state stops at limits.max_landmarks and the rest are counted drops."""
    scenario = small_scenario()
    scenario.estimator.association = "nn"
    scenario.estimator.method = method
    scenario.estimator.particles = 10
    scenario.estimator.limits.max_landmarks = 50
    logic = EstimatorLogic(scenario.estimator, KEYS, scenario.robot.initial_pose)
    rng = np.random.default_rng(0)
    flood = RangeBearingScan(stamp_ns=1, seq=0, observations=[
        RangeBearing(range=float(r), bearing=float(b)) for r, b in zip(rng.uniform(1, 100, 10_000),
                                                                      rng.uniform(-1.5, 1.5, 10_000))])
    logic.on_input(KEYS.scan, encode(flood))
    logic.on_input(KEYS.odom, encode(Odometry(stamp_ns=2, seq=0, v=0.0, omega=0.0, dt=0.1)))
    held = len(logic.ekf.landmark_ids) if logic.ekf is not None else len(logic.particles._held)
    assert held == 50
    assert logic.drops.counts[f"{KEYS.scan}: landmark limit reached"] == 10_000 - 50


def test_an_input_larger_than_the_limit_is_refused_before_it_is_decoded():
    scenario = small_scenario()
    scenario.estimator.limits.max_message_bytes = 1000
    logic = EstimatorLogic(scenario.estimator, KEYS, scenario.robot.initial_pose)
    big = encode(RangeBearingScan(stamp_ns=1, seq=0, observations=[RangeBearing(range=1.0, bearing=0.0)] * 100))
    assert len(big) > 1000
    logic.on_input(KEYS.scan, big)
    assert logic.drops.counts == {f"{KEYS.scan}: message too large": 1}
    assert logic.sequencers["scan"].next_seq == 0 and len(logic.sequencers["scan"]) == 0  # its seq is not taken


@pytest.mark.slow
def test_a_flood_of_a_hundred_thousand_hostile_inputs_leaves_memory_bounded():
    """100,000 inputs an attacker might send (duplicates, impossible values, seqs out of reach,
    10,000-observation scans): all counted drops, and the estimator's memory does not grow with them."""
    import tracemalloc

    scenario = small_scenario()
    logic = EstimatorLogic(scenario.estimator, KEYS, scenario.robot.initial_pose)
    real = Odometry(stamp_ns=100_000_000, seq=0, v=0.5, omega=0.0, dt=0.1)
    logic.on_input(KEYS.odom, encode(real))
    wide = encode(RangeBearingScan(stamp_ns=1, seq=0, observations=[RangeBearing(range=1.0, bearing=0.0)] * 10_001))
    kinds = [encode(real), encode(msgspec.structs.replace(real, seq=1, v=1e200)), wide]
    tracemalloc.start()
    try:
        for i in range(100_000):
            if i % 3 == 2:
                logic.on_input(KEYS.odom, encode(msgspec.structs.replace(real, seq=10**6 + i)))  # far ahead
            elif i % 300 == 4:  # impossible values claiming seqs ahead: refused seqs remembered, within a bound
                tiny = RangeBearingScan(stamp_ns=1, seq=i, observations=[], range_std=1e-300)
                logic.on_input(KEYS.scan, encode(tiny))
            else:
                wide_scan = i % 300 == 1
                logic.on_input(KEYS.scan if wide_scan else KEYS.odom, kinds[2] if wide_scan else kinds[i % 2])
            if i == 1000:
                tracemalloc.reset_peak()
                base = tracemalloc.get_traced_memory()[0]
        current, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    assert logic.drops.total == 100_000
    assert current - base < 2 << 20 and peak - base < 16 << 20, (current - base, peak - base)


@pytest.mark.parametrize("method", METHODS)
def test_a_logic_restored_from_a_checkpoint_and_fed_what_it_lacks_gives_the_uninterrupted_bytes(method):
    """A checkpoint taken anywhere (some seqs held out of order, a step prepared ahead) restored
    and fed every input again in another order, skipping those it has (has_input): its outputs
    continue the uninterrupted run's byte for byte, and nothing counts as a drop."""
    scenario = small_scenario()
    scenario.estimator.method = method
    inputs = [(k, d) for k, d in generate_inputs(scenario, KEYS) if k in (KEYS.odom, KEYS.scan)]
    rng = np.random.default_rng(3)
    arrival = [inputs[i] for i in np.argsort(np.arange(len(inputs)) + rng.uniform(0, 30, len(inputs)))]
    uninterrupted, reference = run_estimator(scenario, KEYS, arrival)
    recorded = [inputs[i] for i in np.argsort(np.arange(len(inputs)) + rng.uniform(0, 30, len(inputs)))]
    held = 0
    for cut in sorted(rng.choice(np.arange(5, len(inputs) - 5), 6, replace=False)):
        logic = EstimatorLogic(scenario.estimator, KEYS, scenario.robot.initial_pose)
        before = [o for key, data in arrival[:cut] for o in logic.on_input(key, data)]
        held += sum(len(s) for s in logic.sequencers.values())
        restored = EstimatorLogic.restore(logic.checkpoint())
        assert restored.emitted(KEYS.estimate_pose) == sum(k == KEYS.estimate_pose for k, _ in before)
        after = []
        for key, data in recorded:
            stream = "odom" if key == KEYS.odom else "scan"
            if not restored.has_input(stream, decode(Odometry if stream == "odom" else RangeBearingScan, data).seq):
                after += restored.on_input(key, data)
        after += restored.finish()
        assert before + after == reference, cut
        assert restored.drops.total == 0 and restored.accounting() == uninterrupted.accounting()
    assert held > 0  # some checkpoint held seqs that came out of order


def test_checkpoints_keep_the_newest_whole_files_and_a_failure_to_save_only_stops_them(tmp_path):
    import threading

    from nodes.estimator import CheckpointStore

    scenario = small_scenario()
    inputs = [(k, d) for k, d in generate_inputs(scenario, KEYS) if k in (KEYS.odom, KEYS.scan)]
    logic = EstimatorLogic(scenario.estimator, KEYS, scenario.robot.initial_pose)
    store = CheckpointStore(tmp_path / "ckpt", every=20, keep=3)
    saved = {}
    for key, data in inputs[:100]:
        logic.on_input(key, data)
        state = store.take(logic)
        if state is not None:
            store.save(*state)
            saved[state[0]] = logic.emitted(KEYS.estimate_pose)
    assert sorted(saved) == [20, 40, 60, 80, 100]
    files = store.newest_first()
    assert [f.name for f in files] == [f"estimator-{n:012d}.ckpt" for n in (100, 80, 60)]
    assert all(EstimatorLogic.restore(f.read_bytes()).emitted(KEYS.estimate_pose) == saved[int(f.stem[10:])]
               for f in files)
    (tmp_path / "ckpt").rename(tmp_path / "gone")
    (tmp_path / "ckpt").write_text("a file where the directory was")
    store.save(120, logic.checkpoint())  # cannot write: logged, and no more checkpoints
    assert store.failed and store.take(logic) is None
    other = CheckpointStore(tmp_path / "ckpt2", every=1)
    logic.unpicklable = threading.Lock()
    assert other.take(logic) is None and other.failed


class _Recorder:
    """A stand-in Zenoh session whose ``get`` answers ``recorder/inputs`` from ``inputs``."""

    def __init__(self, inputs, last_seq):
        self.inputs, self.last_seq, self.asked = inputs, last_seq, []

    def get(self, key, payload, timeout, consolidation):
        import json
        from types import SimpleNamespace

        start = json.loads(payload)["from"]
        self.asked.append(start)
        chosen = [(k, d.decode()) for k, d in self.inputs if decode(Header, d).seq >= start.get(KEYS.suffix(k), 0)]
        counts = {k: sum(1 for kk, _ in self.inputs if kk == k) for k in (KEYS.odom, KEYS.scan)}
        body = {"part": 0, "parts": 1, "inputs": chosen, "last_seq": self.last_seq, "counts": counts}
        data = json.dumps(body).encode()
        return [SimpleNamespace(ok=SimpleNamespace(payload=SimpleNamespace(to_bytes=lambda: data)), err=None)]


class _Acks:
    def __init__(self):
        self.counts = {}

    def received(self, key, drained=False, count=1):
        self.counts[key] = self.counts.get(key, 0) + count

    def send(self):
        pass


def test_a_resume_takes_the_newest_checkpoint_the_recorder_covers_and_continues_the_same_bytes(tmp_path):
    """Checkpoints after 50, 100 and 150 inputs; the recorder holds 200 inputs but only the
    estimates up to those of the 125th: the resume passes over the newest checkpoint, takes the
    one after 100, catches up from its seqs, acknowledges every recorded input, and publishes
    from there the bytes an uninterrupted estimator publishes."""
    import threading

    from nodes.estimator import CheckpointStore, _resume

    scenario = small_scenario()
    inputs = [(k, d) for k, d in generate_inputs(scenario, KEYS) if k in (KEYS.odom, KEYS.scan)]
    make = lambda sink=None: EstimatorLogic(scenario.estimator, KEYS, scenario.robot.initial_pose, sink=sink)
    store = CheckpointStore(tmp_path, every=50)
    dead = make()
    for key, data in inputs[:150]:
        dead.on_input(key, data)
        if (state := store.take(dead)) is not None:
            store.save(*state)
        if dead.inputs_seen == 125:
            recorded = {k: dead.emitted(k) - 1 for k in (KEYS.estimate_pose, KEYS.estimate_map, KEYS.estimate_stats)}
    uninterrupted = make()
    reference = [o for key, data in inputs for o in uninterrupted.on_input(key, data)] + uninterrupted.finish()
    published = []
    session = _Recorder(inputs[:200], recorded)
    acks, through = _Acks(), {}
    logic = _resume(session, KEYS, make(lambda k, d: published.append((k, d))), store, acks, threading.Lock(), through)
    assert logic.inputs_seen == 100 + 100 and through == recorded
    assert len(session.asked) == 2 and min(session.asked[1].values()) > 0  # the newest, then the one after 100
    assert acks.counts == {k: sum(1 for kk, _ in inputs[:200] if kk == k) for k in (KEYS.odom, KEYS.scan)}
    for key, data in inputs[200:]:
        logic.on_input(key, data)
    logic.finish()
    assert published == reference[len(reference) - len(published):]
    assert len(published) > len(reference) // 2 and logic.drops.total == 0


def test_a_robot_lost_by_a_heading_slip_is_relocalised_logged_and_counted_not_its_map_remapped(caplog):
    """The estimator as a whole on the slipping ring (tests/test_ekf.py tests the filter's side):
    one relocalisation, logged with where and from what, no landmark re-mapped, the pose found."""
    from slamcore.simulation import slipping_ring

    cfg = small_scenario().estimator
    cfg.v_std, cfg.omega_std, cfg.range_std, cfg.bearing_std = 0.05, 0.02, 0.1, 0.02
    _, start, run = slipping_ring(np.random.default_rng(0), cfg.v_std, cfg.omega_std, cfg.range_std,
                                  cfg.bearing_std, slip=1.0, slip_at=300, steps=500)
    logic = EstimatorLogic(cfg, KEYS, initial_pose=start)
    out = []
    with caplog.at_level("INFO", logger="zslam.estimator"):
        for k, (v, w, dt, scan, _) in enumerate(run):
            stamp = (k + 1) * 100_000_000
            out += logic.on_input(KEYS.odom, encode(Odometry(stamp_ns=stamp, seq=k, v=float(v), omega=float(w), dt=dt)))
            out += logic.on_input(KEYS.scan, encode(RangeBearingScan(stamp_ns=stamp, seq=k, observations=[
                RangeBearing(range=float(r), bearing=float(b), landmark_id=int(lid)) for r, b, lid, _ in scan])))
        out += logic.finish()
    assert (logic.relocalised, logic.remapped) == (1, 0)
    found = [r.getMessage() for r in caplog.records if "relocalised" in r.getMessage()]
    assert len(found) == 1 and "robot lost" in found[0] and "landmarks, chi2" in found[0]
    est = last(out, KEYS.estimate_pose, PoseEstimate)
    truth = run[-1][4]
    assert math.hypot(est.x - truth[0], est.y - truth[1]) < 0.3
    assert abs(math.remainder(est.theta - truth[2], math.tau)) < 0.05
