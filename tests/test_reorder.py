"""The reorder buffer: deterministic release order, rejection of duplicates, stalls."""

import numpy as np

from nodes.reorder import ReorderBuffer


def interleavings(streams, rng, n):
    """Random arrival orders that keep each stream's own order."""
    for _ in range(n):
        idx = {s: 0 for s in streams}
        order = []
        while any(idx[s] < len(streams[s]) for s in streams):
            live = [s for s in streams if idx[s] < len(streams[s])]
            s = live[rng.integers(len(live))]
            order.append((s, streams[s][idx[s]]))
            idx[s] += 1
        yield order


def test_release_order_is_independent_of_arrival_order():
    rng = np.random.default_rng(0)
    odom = [(k * 10, k) for k in range(1, 40)]
    scan = [(k * 30, k) for k in range(0, 14)]  # equal stamps with odom at multiples of 30
    expected = None
    for order in interleavings({"odom": odom, "scan": scan}, rng, 50):
        buf = ReorderBuffer()
        released = []
        for stream, (stamp, seq) in order:
            assert buf.push(stream, stamp, seq, (stream, seq)) == (None, None)
            released += [e.item for e in buf.pop_ready()]
        buf.end("odom")
        buf.end("scan")
        released += [e.item for e in buf.pop_ready()]
        assert len(released) == len(odom) + len(scan)
        if expected is None:
            expected = released
        assert released == expected
    stamps = {("odom", s): t for t, s in odom} | {("scan", s): t for t, s in scan}
    keys = [(stamps[i], 0 if i[0] == "odom" else 1) for i in expected]
    assert keys == sorted(keys)  # odom before scan at equal stamps


def test_waits_for_every_stream_and_rejects_duplicates():
    buf = ReorderBuffer()
    buf.push("scan", 100, 0, "s0")
    assert buf.pop_ready() == []  # odom has not reached 100 yet
    buf.push("odom", 100, 0, "o0")
    # stamps strictly increase per stream, so no odom <= 100 can still come: both go, odom first
    assert [e.item for e in buf.pop_ready()] == ["o0", "s0"]
    buf.push("odom", 110, 1, "o1")
    buf.push("odom", 120, 2, "o2")
    assert buf.pop_ready() == []  # waiting for scan to reach 110
    buf.push("scan", 130, 1, "s1")
    assert [e.item for e in buf.pop_ready()] == ["o1", "o2"]
    assert buf.push("odom", 110, 1, "o1 again") == ("duplicate", None)
    assert buf.push("odom", 105, 3, "older") == ("stamp not increasing", None)


def test_a_silent_stream_stalls_and_its_late_events_are_marked():
    buf = ReorderBuffer(stall_timeout=2.0)
    buf.push("odom", 10, 0, "o0", now=0.0)
    buf.push("odom", 20, 1, "o1", now=0.5)
    assert buf.pop_ready(now=1.0) == [] and buf.check_stalls(1.0) == []
    assert buf.check_stalls(2.5) == ["scan"]
    assert [e.item for e in buf.pop_ready(now=2.5)] == ["o0", "o1"]
    assert buf.stalled_streams() == ["scan"]
    cause, late = buf.push("scan", 15, 0, "s0", now=3.0)
    assert cause is None and late.item == "s0" and late.late
    assert buf.stalled_streams() == []
