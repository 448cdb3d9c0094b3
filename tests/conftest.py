"""Fixtures shared by the process-level tests: background CPU load and process clean-up by PID."""

import os
import signal
import subprocess
import sys
import threading
import time

import pytest

BURN = "import time\nend = time.monotonic() + {seconds}\nwhile time.monotonic() < end:\n    pass\n"


def descendants(pid: int) -> list[int]:
    """Every process below ``pid`` (from /proc), children first."""
    children: dict[int, list[int]] = {}
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
        except (OSError, IndexError, ValueError):
            continue
        children.setdefault(ppid, []).append(int(entry))
    out, todo = [], [pid]
    while todo:
        for child in children.get(todo.pop(), []):
            out.append(child)
            todo.append(child)
    return out


def _start_time(pid: int) -> str | None:
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[19]
    except (OSError, IndexError):
        return None


def kill_tree(proc: subprocess.Popen) -> None:
    """SIGKILL ``proc`` and everything it started, by PID."""
    for pid in [*descendants(proc.pid), proc.pid]:
        try:
            os.kill(pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    proc.wait()


@pytest.fixture
def processes():
    """A list to append started processes to. Every process they start is remembered as it
    appears (by PID and start time, so an orphan is still known), and whatever is still running
    at the end is killed by PID."""
    started: list[subprocess.Popen] = []
    seen: dict[int, str] = {}
    done = threading.Event()

    def track():
        while not done.wait(0.1):
            for proc in list(started):
                for pid in descendants(proc.pid):
                    seen.setdefault(pid, _start_time(pid))

    tracker = threading.Thread(target=track, daemon=True)
    tracker.start()
    yield started
    done.set()
    tracker.join()
    for proc in started:
        for pid in descendants(proc.pid):
            seen.setdefault(pid, _start_time(pid))
        if proc.poll() is None:
            proc.kill()
        proc.wait()
    for pid, start in seen.items():
        if start is not None and _start_time(pid) == start:
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass


def still_running(pids_and_starts: dict[int, str]) -> list[int]:
    """Which of these (pid, start time) processes are still alive."""
    return [pid for pid, start in pids_and_starts.items() if start is not None and _start_time(pid) == start]


def snapshot(proc: subprocess.Popen) -> dict[int, str]:
    """``proc``'s descendants now, with their start times."""
    return {pid: _start_time(pid) for pid in descendants(proc.pid)}


@pytest.fixture
def cpu_load():
    """Two processes burning a core each for the test (at most 10 minutes), stopped by handle."""
    burners = [subprocess.Popen([sys.executable, "-c", BURN.format(seconds=600)]) for _ in range(2)]
    time.sleep(0.2)
    yield burners
    for p in burners:
        p.kill()
        p.wait()
