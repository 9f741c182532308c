"""genie4d_ros.child_process: a spawned child answers requests until a None, a dead child is reported as an error
instead of a hang, and stop/join end it within a bound."""
from __future__ import annotations

import time

from genie4d_ros.child_process import ChildProcess, requests_until_stop


def _doubler(factor: int, requests, results) -> None:
    for x in requests_until_stop(requests, poll_s=0.1):
        if x == "die":
            raise SystemExit(3)
        results.put(("value", x * factor))


def test_child_answers_until_stopped_and_a_dead_child_is_an_error() -> None:
    child = ChildProcess(_doubler, (2,), "doubler")
    try:
        child.put(21)
        assert child.reply() == ("value", 42)
        child.put("die")
        kind, message = child.reply()
        assert kind == "error" and "doubler process exited (code 3)" in message and not child.alive
    finally:
        child.stop()
        child.join(0.5)
    assert child.reply() is None  # stopping: no wait


def test_stop_and_join_end_a_live_child_quickly() -> None:
    child = ChildProcess(_doubler, (3,), "doubler")
    child.put(1)
    assert child.reply() == ("value", 3)
    t0 = time.monotonic()
    child.stop()
    child.join(2.0)
    assert not child.alive and time.monotonic() - t0 < 2.0


def test_idle_priority_runs_the_block_under_sched_idle_and_restores() -> None:
    """Optional work (the map's background steps) runs under SCHED_IDLE; the thread's policy and niceness are
    back afterwards, also when the block raises."""
    import os

    from genie4d_ros.child_process import idle_priority

    nice = os.getpriority(os.PRIO_PROCESS, 0)
    with idle_priority():
        assert os.sched_getscheduler(0) == os.SCHED_IDLE
    assert os.sched_getscheduler(0) == os.SCHED_OTHER and os.getpriority(os.PRIO_PROCESS, 0) == nice
    try:
        with idle_priority():
            raise ValueError("inside")
    except ValueError:
        pass
    assert os.sched_getscheduler(0) == os.SCHED_OTHER


def _twice(requests, results) -> None:
    for x in requests_until_stop(requests, poll_s=0.1):
        results.put(("value", x))
        results.put(("later", x + 1))  # sent unasked, after the answer


def test_poll_takes_what_the_child_sent_unasked_without_waiting() -> None:
    child = ChildProcess(_twice, (), "twice")
    try:
        assert child.poll() is None  # nothing there: no wait, no error
        child.put(1)
        assert child.reply() == ("value", 1)
        deadline = time.monotonic() + 10
        got = None
        while got is None and time.monotonic() < deadline:
            got = child.poll()
            time.sleep(0.01)
        assert got == ("later", 2) and child.poll() is None
    finally:
        child.stop()
        child.join(2.0)
