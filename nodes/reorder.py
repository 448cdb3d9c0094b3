"""Deterministic ordering of the estimator's inputs (DESIGN.md section 5).

Events are released in ``(stamp_ns, stream rank, seq)`` order, odom ranked before scan. Each
stream's stamps must strictly increase; an event is released once every other stream's
watermark (its last stamp) has reached the event's stamp, or that stream has ended. A stream
that stays silent past a timeout while it blocks the buffer is declared stalled and stops
blocking; events it delivers later than what was already released are handed out as *late*.
Time (``now``) is passed in; nothing here reads a clock.
"""

import heapq
from dataclasses import dataclass, field

RANKS = {"odom": 0, "scan": 1}


@dataclass(order=True)
class Event:
    stamp_ns: int
    rank: int
    seq: int
    stream: str = field(compare=False)
    item: object = field(compare=False)
    late: bool = field(default=False, compare=False)


class ReorderBuffer:
    def __init__(self, streams=("odom", "scan"), stall_timeout: float = 5.0):
        self.streams = tuple(streams)
        self.stall_timeout = stall_timeout
        self._heap: list[Event] = []
        self.watermark: dict[str, int | None] = {s: None for s in self.streams}
        self.last_seq: dict[str, int] = {s: -1 for s in self.streams}
        self.ended: dict[str, bool] = {s: False for s in self.streams}
        self.stalled: dict[str, bool] = {s: False for s in self.streams}
        self._last_arrival: dict[str, float | None] = {s: None for s in self.streams}
        self._released: tuple[int, int] | None = None
        self._waiting_since: float | None = None

    def __len__(self) -> int:
        return len(self._heap)

    def push(self, stream: str, stamp_ns: int, seq: int, item, now: float = 0.0):
        """Add an event. Returns (cause, None) if it is rejected, (None, late_event) if it comes
        after what was released (a stalled stream), else (None, None)."""
        wm = self.watermark[stream]
        if wm is not None and stamp_ns <= wm:
            if seq <= self.last_seq[stream]:
                return "duplicate", None
            return "stamp not increasing", None
        self.watermark[stream] = stamp_ns
        self.last_seq[stream] = max(seq, self.last_seq[stream])
        self._last_arrival[stream] = now
        self.stalled[stream] = False
        ev = Event(stamp_ns, RANKS[stream], seq, stream, item)
        if self._released is not None and (stamp_ns, ev.rank) < self._released:
            ev.late = True
            return None, ev
        heapq.heappush(self._heap, ev)
        if self._waiting_since is None:
            self._waiting_since = now
        return None, None

    def peek(self) -> Event | None:
        """The next event to be released, if any (without releasing it)."""
        return self._heap[0] if self._heap else None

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

    def pop_ready(self, now: float = 0.0, flush: bool = False) -> list[Event]:
        """Release every event whose turn has come (all of them with ``flush``)."""
        out = []
        while self._heap and (flush or not self._blockers(self._heap[0])):
            ev = heapq.heappop(self._heap)
            self._released = (ev.stamp_ns, ev.rank)
            out.append(ev)
        if not self._heap:
            self._waiting_since = None
        elif out or self._waiting_since is None:
            self._waiting_since = now  # a new head starts waiting
        return out

    def check_stalls(self, now: float) -> list[str]:
        """Declare streams stalled that block the buffer and were silent past the timeout."""
        if not self._heap:
            return []
        newly = []
        for s in self._blockers(self._heap[0]):
            since = self._last_arrival[s]
            if since is None:
                since = self._waiting_since if self._waiting_since is not None else now
            if now - since > self.stall_timeout:
                self.stalled[s] = True
                newly.append(s)
        return newly

    def stalled_streams(self) -> list[str]:
        return [s for s in self.streams if self.stalled[s]]
