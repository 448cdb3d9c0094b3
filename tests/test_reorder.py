"""Input ordering: each stream put back in seq order, then merged by stamp; what is accepted
depends on the streams' messages, never on their arrival order."""

import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from nodes.reorder import CompletionTracker, ReorderBuffer, StreamSequencer, format_runs, gaps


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


def test_merge_waits_for_every_stream_and_refuses_stamps_that_do_not_increase():
    buf = ReorderBuffer()
    buf.push("scan", 100, 0, "s0")
    assert buf.pop_ready() == [] and buf.head_blockers() == ["odom"]
    buf.push("odom", 100, 0, "o0")
    # stamps strictly increase per stream, so no odom <= 100 can still come: both go, odom first
    assert [e.item for e in buf.pop_ready()] == ["o0", "s0"]
    buf.push("odom", 110, 1, "o1")
    buf.push("odom", 120, 2, "o2")
    assert buf.pop_ready() == []  # waiting for scan to reach 110
    buf.push("scan", 130, 1, "s1")
    assert [e.item for e in buf.pop_ready()] == ["o1", "o2"]
    assert buf.push("odom", 105, 3, "older") == ("stamp not increasing", None)


def test_a_stream_the_caller_declares_stalled_stops_blocking_and_its_late_events_are_marked():
    buf = ReorderBuffer()
    buf.push("odom", 10, 0, "o0")
    buf.push("odom", 20, 1, "o1")
    assert buf.pop_ready() == [] and buf.head_blockers() == ["scan"]
    buf.stall("scan")
    assert [e.item for e in buf.pop_ready()] == ["o0", "o1"]
    assert buf.stalled_streams() == ["scan"]
    cause, late = buf.push("scan", 15, 0, "s0")
    assert cause is None and late.item == "s0" and late.late
    assert buf.stalled_streams() == []


def test_sequencer_takes_each_seq_once_in_order():
    sq = StreamSequencer(max_ahead=10)
    assert sq.offer(2, "c") is None and sq.take() == []
    assert sq.offer(0, "a") is None and sq.take() == [(0, "a")]
    assert sq.offer(1, "b") is None and sq.take() == [(1, "b"), (2, "c")]
    assert sq.offer(1, "b again") == "duplicate seq"
    assert sq.offer(5, "e") is None and sq.offer(5, "e again") == "duplicate seq"
    assert sq.offer(13, "far") == "seq too far ahead of the stream"
    assert sq.set_end(4) == [(5, "e")]  # past the end marker: handed back, refused
    assert sq.offer(9, "after") == "seq after the stream's end marker"
    assert not sq.complete
    assert sq.give_up_gaps() == [] and sq.missing_runs == [(3, 4)] and sq.complete


def test_giving_up_a_gap_releases_what_waited_behind_it():
    sq = StreamSequencer()
    for seq in (0, 3, 4):
        sq.offer(seq, seq)
    assert sq.take() == [(0, 0)]
    assert sq.lowest_held() == 3
    assert sq.give_up_gaps(sq.lowest_held() - 1) == [] and sq.missing_runs == [(1, 2)]
    assert sq.take() == [(3, 3), (4, 4)]


def test_a_refused_seq_is_passed_as_dropped_once_the_next_valid_message_is_in():
    """A source's message refused for its content (the estimator counted the drop) holds its
    stream up only until the next valid message; a valid message of that seq taken before then
    wins, and junk claiming seqs ahead never displaces the real messages that follow in order."""
    sq = StreamSequencer(max_ahead=100)
    sq.offer(0, "a")
    assert sq.take() == [(0, "a")]
    sq.refuse(1)
    assert sq.take() == [] and not sq.has(1)  # a valid seq 1 is still welcome
    sq.offer(2, "c")
    assert sq.take() == [(2, "c")] and sq.refused_passed == 1 and sq.missing_runs == []
    assert sq.offer(1, "b, late") == "duplicate seq"
    sq.refuse(3)
    assert sq.offer(3, "d") is None and sq.take() == [(3, "d")] and sq.refused_passed == 1
    for seq in range(5, 60):  # junk claiming the seqs ahead, before the real ones come
        sq.refuse(seq)
    for seq in range(4, 60):
        assert sq.offer(seq, seq) is None and sq.take() == [(seq, seq)]
    assert sq.refused_passed == 1
    sq.refuse(61)
    sq.refuse(63)
    sq.offer(64, "h")
    assert sq.take() == [] and sq.set_end(70) == []
    assert sq.give_up_gaps() == [(64, "h")]  # 61 and 63 dropped, the others never came
    assert sq.refused_passed == 3 and sq.missing_runs == [(60, 60), (62, 62), (65, 70)] and sq.complete
    long = StreamSequencer()
    long.offer(5000, "far")  # held throughout: take looks along the run of refused seqs once, not each time
    for seq in range(3000):
        long.refuse(seq)
        assert long.take() == []
    long.offer(3000, "next")
    assert long.take() == [(3000, "next")] and long.refused_passed == 3000
    few = StreamSequencer(max_refused=2)  # memory bound: past it a refused seq waits as any hole
    for seq in (0, 1, 2):
        few.refuse(seq)
    few.offer(3, "d")
    assert few.take() == [] and few.give_up_gaps(2) == [] and few.missing_runs == [(2, 2)]
    assert few.take() == [(3, "d")] and few.refused_passed == 2


def _run(arrivals, last_seq):
    """Arrivals of (stream, seq, stamp) through a sequencer per stream and the merge buffer:
    returns what was released and what was refused, as sets and the release order."""
    seqs = {s: StreamSequencer(max_ahead=1000) for s in ("odom", "scan")}
    buf = ReorderBuffer()
    released, refused = [], []

    def accept(stream, taken):
        for seq, stamp in taken:
            cause, _ = buf.push(stream, stamp, seq, (stream, seq))
            if cause:
                refused.append((stream, seq, cause))

    for stream, seq, stamp in arrivals:
        if stamp is None:  # a message refused for its content
            seqs[stream].refuse(seq)
            refused.append((stream, seq, "content"))
        else:
            cause = seqs[stream].offer(seq, stamp)
            if cause:
                refused.append((stream, seq, cause))
                continue
        accept(stream, seqs[stream].take())
        released += [e.item for e in buf.pop_ready()]
    for stream, sq in seqs.items():
        for seq, _ in sq.set_end(last_seq[stream]):
            refused.append((stream, seq, "after end"))
        accept(stream, sq.give_up_gaps())
        buf.end(stream)
        released += [e.item for e in buf.pop_ready()]
    return released, sorted(set(refused)), {s: sq.missing_runs for s, sq in seqs.items()}


message = st.tuples(st.sampled_from(["odom", "scan"]), st.integers(0, 30), st.integers(0, 400))


@settings(max_examples=200, deadline=None)
@given(st.lists(message, max_size=60), st.randoms(use_true_random=False))
def test_what_is_accepted_and_its_order_do_not_depend_on_arrival_order(messages, rnd):
    """Duplicates, gaps, old and future stamps included: with distinct messages per (stream,
    seq), any arrival order that keeps each stream's own order gives the same result as any other."""
    unique = {}
    for stream, seq, stamp in messages:
        unique.setdefault((stream, seq), stamp)
    per = {s: [(s, q, t) for (st_, q), t in unique.items() if st_ == s] for s in ("odom", "scan")}
    for s in per:
        rnd.shuffle(per[s])  # a stream's messages may themselves arrive out of seq order
    last = {"odom": 25, "scan": 25}
    rng = np.random.default_rng(rnd.randrange(2**32))
    results = []
    for order in interleavings(per, rng, 3):
        results.append(_run([m for _, m in order], last))
    shuffled = [m for ms in per.values() for m in ms]
    rnd.shuffle(shuffled)
    results.append(_run(shuffled, last))
    assert all(r == results[0] for r in results)
    released, refused, missing = results[0]
    for s in ("odom", "scan"):
        got = {q for st_, q in released if st_ == s} | {q for st_, q, c in refused if st_ == s}
        lost = {q for a, b in missing[s] for q in range(a, b + 1)}
        assert got | lost >= set(range(26))  # every seq up to the end is accounted for


@settings(max_examples=200, deadline=None)
@given(st.lists(message, max_size=60), st.lists(st.tuples(st.sampled_from(["odom", "scan"]), st.integers(0, 30)),
                                                max_size=20), st.randoms(use_true_random=False))
def test_refused_messages_change_nothing_in_seq_order_whatever_the_interleaving(messages, junk, rnd):
    """Refused messages (junk claiming any seq, or a source's message refused for its content)
    among each stream's messages in seq order: every interleaving of the two streams gives the
    same result, every valid message is taken, and every seq up to the end is taken, passed as
    refused or missing."""
    unique = {}
    for stream, seq, stamp in messages:
        unique.setdefault((stream, seq), stamp)
    per = {s: sorted((q, 0, t) for (st_, q), t in unique.items() if st_ == s) for s in ("odom", "scan")}
    for stream, seq in junk:  # junk just before the real message of its seq (FIFO), or where one would be
        per[stream].append((seq, -1, None))
    per = {s: [(s, q, t) for q, _, t in sorted(ms, key=lambda m: m[:2])] for s, ms in per.items()}
    last = {"odom": 25, "scan": 25}
    rng = np.random.default_rng(rnd.randrange(2**32))
    results = [_run([m for _, m in order], last) for order in interleavings(per, rng, 4)]
    assert all(r == results[0] for r in results)
    released, refused, missing = results[0]
    for s in ("odom", "scan"):
        valid = {q for (st_, q) in unique if st_ == s and q <= 25}
        by_stamp = {q for st_, q, c in refused if st_ == s and c == "stamp not increasing"}
        assert {q for st_, q in released if st_ == s} | by_stamp == valid  # none displaced by junk
        lost = {q for a, b in missing[s] for q in range(a, b + 1)}
        assert not lost & valid
        assert valid | lost | {q for st_, q in junk if st_ == s} >= set(range(26))


def test_completion_needs_every_seq_up_to_the_end_marker():
    t = CompletionTracker()
    for seq in (0, 1, 3):
        t.seen("k", seq)
    t.ended("k", 3)
    assert not t.complete() and t.missing_runs("k") == [(2, 2)]
    t.seen("k", 999)  # a far seq does not stand in for the missing one
    assert not t.complete()
    t.seen("k", 2)
    assert t.complete() and t.missing_runs("k") == []
    assert not t.complete(["k", "other"])  # a stream without its end marker is not complete


def test_runs_are_named_and_found_in_work_bounded_by_what_was_received():
    assert format_runs([(3, 3), (7, 9), (12, 12)]) == "3, 7-9, 12"
    assert format_runs([(a, a) for a in range(0, 40, 2)], limit=2) == "0, 2, ..."
    assert gaps([0, 1, 3, 7, 8], 0, 10) == [(2, 2), (4, 6), (9, 10)]
    huge = 2 ** 60  # one bad end marker: the answer is immediate, not a walk over the span
    assert gaps([0, 1], 0, huge) == [(2, huge)]
    sq = StreamSequencer()
    sq.offer(0, "a")
    sq.take()
    sq.set_end(huge)
    assert sq.give_up_gaps() == [] and sq.missing_runs == [(1, huge)] and sq.missing_count == huge
    t = CompletionTracker()
    t.seen("k", 0)
    t.ended("k", huge)
    assert t.missing_runs("k") == [(1, huge)]
