"""Deterministic ordering of the estimator's inputs (DESIGN.md section 5), in two stages.

1. :class:`StreamSequencer`, one per input stream, puts the stream back in ``seq`` order (every
   source counts from 0). Each seq is taken exactly once, in order; a seq seen again is a
   duplicate, a seq past the stream's end marker or too far ahead of the next one is refused. So
   what is accepted depends only on which messages a stream carried, not on when they arrived.
   A seq that never comes is *missing*: it is named once the stream is declared ended. A seq
   whose only message was refused (a counted drop: implausible, invalid or too large, its
   header readable) is passed as dropped once the valid message that comes next in seq order
   is in: over a FIFO transport the seq's own message, had there been a valid one, would have
   come first.
2. :class:`ReorderBuffer` merges the sequenced streams in ``(stamp_ns, stream rank, seq)`` order,
   odom ranked before scan. Each stream's accepted stamps strictly increase; an event is released
   once every other stream's watermark (its last stamp) has reached the event's stamp, or that
   stream has ended or was declared stalled (a dead producer in a live run). Events a stalled
   stream delivers later than what was already released are handed out as *late*.

Nothing here reads a clock: stall decisions are taken by the caller.
"""

import heapq
from dataclasses import dataclass

RANKS = {"odom": 0, "scan": 1}
INPUT_STREAMS = tuple(RANKS)


def format_runs(runs: list[tuple[int, int]], limit: int = 8) -> str:
    """'3, 7-9, 12' for the runs [(3, 3), (7, 9), (12, 12)] (the first ``limit``, then '...')."""
    text = ", ".join(f"{a}" if a == b else f"{a}-{b}" for a, b in runs[:limit])
    return text + (", ..." if len(runs) > limit else "")


def run_length(runs: list[tuple[int, int]]) -> int:
    """How many seqs the runs hold."""
    return sum(b - a + 1 for a, b in runs)


def gaps(received, start: int, last: int) -> list[tuple[int, int]]:
    """The runs of seqs from ``start`` to ``last`` not among ``received`` (ascending): work in
    proportion to what was received, never to the span, which one bad end marker can make huge."""
    runs, nxt = [], start
    for s in received:
        if s > last:
            break
        if s > nxt:
            runs.append((nxt, s - 1))
        nxt = max(nxt, s + 1)
    if nxt <= last:
        runs.append((nxt, last))
    return runs


class StreamSequencer:
    """One stream's messages in seq order, each seq once."""

    def __init__(self, max_ahead: int = 65536, max_refused: int = 4096):
        self.max_ahead = max_ahead
        self.max_refused = max_refused  # refused seqs remembered at once (past it they wait as any hole)
        self.next_seq = 0
        self.last_seq: int | None = None  # from the end marker, once known
        self._pending: dict[int, object] = {}
        self._refused: set[int] = set()  # seqs not yet passed whose only messages were refused
        self._walked: tuple[int, int] | None = None  # (a, b): seqs a..b-1 refused, none held (take's last look)
        self.refused_passed = 0  # seqs passed as dropped: their messages were refused
        self.missing_runs: list[tuple[int, int]] = []  # seqs declared lost (never received)

    def __len__(self) -> int:
        return len(self._pending)

    def has(self, seq: int) -> bool:
        """Whether ``seq`` was taken, given up or is held: offered again, it is a duplicate."""
        return seq < self.next_seq or seq in self._pending

    def offer(self, seq: int, item) -> str | None:
        """Hold ``item`` as the stream's message ``seq``; returns the cause if it is refused."""
        if self.has(seq):
            return "duplicate seq"
        if self.last_seq is not None and seq > self.last_seq:
            return "seq after the stream's end marker"
        if seq >= self.next_seq + self.max_ahead:
            return "seq too far ahead of the stream"
        if self._walked is not None and seq < self._walked[1]:
            self._walked = None
        self._pending[seq] = item
        return None

    def refuse(self, seq: int) -> None:
        """A message claiming ``seq`` was refused (and counted as a drop): unless a valid message
        of that seq comes before the valid message next after it in seq order (refused seqs in
        between passed with it), the seq is passed, not waited for."""
        if (self.next_seq <= seq < self.next_seq + self.max_ahead and seq not in self._pending
                and len(self._refused) < self.max_refused and (self.last_seq is None or seq <= self.last_seq)):
            self._refused.add(seq)

    def take(self) -> list[tuple[int, object]]:
        """The messages now next in seq order (contiguous from ``next_seq``, passing refused
        seqs that the valid message next after them has overtaken)."""
        out = []
        pending, refused = self._pending, self._refused
        while True:
            seq = self.next_seq
            if seq in pending:
                out.append((seq, pending.pop(seq)))
                if refused:
                    refused.discard(seq)
            elif pending and seq in refused:
                walked = self._walked
                after = walked[1] if walked is not None and walked[0] == seq else seq + 1  # each seq looked at once
                while after in refused:
                    after += 1
                if after not in pending:
                    self._walked = (seq, after)
                    return out
                self._walked = None
                for passed in range(seq, after):  # the refused seqs right before a valid message
                    refused.discard(passed)
                self.refused_passed += after - seq
                seq = after - 1
            else:
                return out
            self.next_seq = seq + 1

    def set_end(self, last_seq: int) -> list[tuple[int, object]]:
        """The stream's last seq is ``last_seq``: returns the held messages past it (refused)."""
        self.last_seq = last_seq
        self._refused = {s for s in self._refused if s <= last_seq}
        beyond = sorted(s for s in self._pending if s > last_seq)
        return [(s, self._pending.pop(s)) for s in beyond]

    @property
    def complete(self) -> bool:
        """Every seq up to the end marker's has been taken."""
        return self.last_seq is not None and self.next_seq > self.last_seq

    def give_up_gaps(self, upto: int | None = None) -> list[tuple[int, object]]:
        """Declare the seqs not received up to ``upto`` (default: the end marker's last seq, or
        the highest held) missing, and take everything held up to there in order."""
        if upto is None:
            upto = self.last_seq if self.last_seq is not None else max(self._pending, default=self.next_seq - 1)
        out = []
        for seq in sorted(s for s in self._pending if s <= upto):
            if seq > self.next_seq:
                self._pass_gap(seq - 1)
            out.append((seq, self._pending.pop(seq)))
            self.next_seq = seq + 1
        if upto >= self.next_seq:
            self._pass_gap(upto)
        return out

    def _pass_gap(self, upto: int) -> None:
        """Pass the seqs from ``next_seq`` to ``upto``, none of them held: the refused ones as
        dropped, the rest as missing."""
        lo = self.next_seq
        for seq in sorted(s for s in self._refused if lo <= s <= upto):
            if seq > lo:
                self.missing_runs.append((lo, seq - 1))
            self._refused.discard(seq)
            self.refused_passed += 1
            lo = seq + 1
        if lo <= upto:
            self.missing_runs.append((lo, upto))
        self.next_seq = upto + 1

    @property
    def missing_count(self) -> int:
        return run_length(self.missing_runs)

    def lowest_held(self) -> int | None:
        """The lowest seq held back (waiting for an earlier one), if any."""
        return min(self._pending, default=None)



@dataclass
class Event:
    stamp_ns: int
    rank: int
    seq: int
    stream: str
    item: object
    late: bool = False


class ReorderBuffer:
    def __init__(self, streams=INPUT_STREAMS):
        self.streams = tuple(streams)
        self._heap: list[tuple[int, int, int, Event]] = []  # (stamp_ns, rank, seq, event): release order
        self.watermark: dict[str, int | None] = {s: None for s in self.streams}
        self.ended: dict[str, bool] = {s: False for s in self.streams}
        self.stalled: dict[str, bool] = {s: False for s in self.streams}
        self._released: tuple[int, int] | None = None

    def __len__(self) -> int:
        return len(self._heap)

    def push(self, stream: str, stamp_ns: int, seq: int, item):
        """Add the stream's next event (in seq order). Returns (cause, None) if it is rejected,
        (None, late_event) if it comes after what was released (a stalled stream), else
        (None, None)."""
        wm = self.watermark[stream]
        if wm is not None and stamp_ns <= wm:
            return "stamp not increasing", None
        self.watermark[stream] = stamp_ns
        self.stalled[stream] = False
        ev = Event(stamp_ns, RANKS[stream], seq, stream, item)
        if self._released is not None and (stamp_ns, ev.rank) < self._released:
            ev.late = True
            return None, ev
        heapq.heappush(self._heap, (stamp_ns, ev.rank, seq, ev))
        return None, None

    def peek(self) -> Event | None:
        """The next event to be released, if any (without releasing it)."""
        return self._heap[0][3] if self._heap else None

    def end(self, stream: str) -> None:
        """The stream will send nothing more."""
        self.ended[stream] = True

    def all_ended(self) -> bool:
        return all(self.ended.values())

    def _blockers(self, ev: Event) -> list[str]:
        out = []
        for s in self.streams:
            if s == ev.stream or self.ended[s] or self.stalled[s]:
                continue
            wm = self.watermark[s]
            if wm is None or wm < ev.stamp_ns:
                out.append(s)
        return out

    def head_blockers(self) -> list[str]:
        """The streams the next event waits for."""
        return self._blockers(self._heap[0][3]) if self._heap else []

    def stall(self, stream: str) -> None:
        """Stop waiting for ``stream`` (declared dead by the caller) until it delivers again."""
        self.stalled[stream] = True

    def pop_ready(self, flush: bool = False) -> list[Event]:
        """Release every event whose turn has come (all of them with ``flush``)."""
        out = []
        while self._heap and (flush or not self._blockers(self._heap[0][3])):
            ev = heapq.heappop(self._heap)[3]
            self._released = (ev.stamp_ns, ev.rank)
            out.append(ev)
        return out

    def stalled_streams(self) -> list[str]:
        return [s for s in self.streams if self.stalled[s]]


class CompletionTracker:
    """Whether announced streams are complete: each has had its end marker and every seq from 0
    to the marker's ``last_seq`` (an end marker can overtake its stream's last messages)."""

    def __init__(self):
        self._next: dict[str, int] = {}  # key -> lowest seq not yet seen
        self._ahead: dict[str, set[int]] = {}  # key -> seqs seen above it
        self.last_seq: dict[str, int] = {}  # key -> last seq announced by its end marker

    def seen(self, key: str, seq: int) -> None:
        nxt = self._next.get(key, 0)
        if seq < nxt:
            return
        ahead = self._ahead.setdefault(key, set())
        ahead.add(seq)
        while nxt in ahead:
            ahead.discard(nxt)
            nxt += 1
        self._next[key] = nxt

    def ended(self, key: str, last_seq: int) -> None:
        self.last_seq.setdefault(key, last_seq)

    def complete(self, keys=None) -> bool:
        """Every announced stream (or each of ``keys``, which must all be announced) is complete."""
        keys = self.last_seq.keys() if keys is None else keys
        return all(k in self.last_seq and self._next.get(k, 0) > self.last_seq[k] for k in keys)

    def missing_runs(self, key: str) -> list[tuple[int, int]]:
        """The runs of seqs up to the end marker's that were not seen."""
        last = self.last_seq.get(key)
        if last is None:
            return []
        return gaps(sorted(self._ahead.get(key, ())), self._next.get(key, 0), last)
