"""``zslam diff A B``: compare the estimate channels of two logs message by message, byte for byte."""

import json

from zslam.logread import LogReader

COMPARED = ("estimate/pose", "estimate/map", "estimate/stats")


def _by_suffix(path) -> dict[str, list[tuple[int, int, bytes]]]:
    """The compared channels of a log (nothing else is kept), each in seq order."""
    out: dict[str, list] = {s: [] for s in COMPARED}
    for topic, stamp, seq, data in LogReader(path).messages(_EstimateTopics()):
        out[topic.rsplit("/", 2)[-2] + "/" + topic.rsplit("/", 1)[-1]].append((seq, stamp, data))
    for s in out:
        out[s].sort(key=lambda m: m[0])
    return out


class _EstimateTopics:
    """Any namespace's estimate/pose, estimate/map and estimate/stats (a topic filter)."""

    def __contains__(self, topic: str) -> bool:
        return topic.endswith(tuple("/" + s for s in COMPARED))


def _first_field_difference(a, b, path="$"):
    if type(a) is not type(b):
        return path, a, b
    if isinstance(a, dict):
        for k in list(a) + [k for k in b if k not in a]:
            if k not in a or k not in b:
                return f"{path}.{k}", a.get(k, "<missing>"), b.get(k, "<missing>")
            d = _first_field_difference(a[k], b[k], f"{path}.{k}")
            if d:
                return d
        return None
    if isinstance(a, list):
        for i, (x, y) in enumerate(zip(a, b)):
            d = _first_field_difference(x, y, f"{path}[{i}]")
            if d:
                return d
        if len(a) != len(b):
            return f"{path} length", len(a), len(b)
        return None
    return None if a == b and repr(a) == repr(b) else (path, a, b)


def compare(path_a, path_b) -> str | None:
    """None if the estimate channels are identical, else a one-line description of the first difference."""
    a, b = _by_suffix(path_a), _by_suffix(path_b)
    if not any(a.values()) and not any(b.values()):
        return "neither log has estimate channels"
    for s in COMPARED:
        for i, (ma, mb) in enumerate(zip(a[s], b[s])):
            if ma[2] == mb[2]:
                continue
            try:
                d = _first_field_difference(json.loads(ma[2]), json.loads(mb[2]))
            except ValueError:
                d = None
            where = f"{s}, message {i}, stamp_ns {ma[1]}"
            if d:
                return f"{where}: field {d[0]}: {d[1]!r} != {d[2]!r}"
            return f"{where}: bytes differ"
        if len(a[s]) != len(b[s]):
            return f"{s}: {len(a[s])} messages in A, {len(b[s])} in B"
    return None


def add_arguments(parser) -> None:
    parser.description = ("Compares the estimate/pose, estimate/map and estimate/stats channels of A and B message "
                          "by message, byte for byte. Exit 0 identical, 1 different, 2 trouble (as cmp).")
    parser.add_argument("a")
    parser.add_argument("b")


def run(args) -> int:
    d = compare(args.a, args.b)
    if d is None:
        print("identical")
        return 0
    print(d)
    return 1
