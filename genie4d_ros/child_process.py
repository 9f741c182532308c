"""A node's heavy stage in a child process of its own (its own interpreter: it never holds the node's GIL): a spawned,
daemonic process fed through a request queue and answering on a result queue. Used by ``vigs_slam``'s Gaussian
mapping and loop closure.

Parent side: :class:`ChildProcess` (start, wait for a reply while the child lives, stop within a bound). Child side:
:func:`requests_until_stop` (the requests until a None or until the parent is gone: a ``kill -9`` of the node must
not leave its child behind).
"""
from __future__ import annotations

import os
import queue
from collections.abc import Callable, Iterator
from contextlib import contextmanager


def requests_until_stop(requests, poll_s: float = 1.0) -> Iterator[object]:
    """In the child: each request in turn, until a None arrives or the parent process is gone."""
    parent_pid = os.getppid()
    while True:
        try:
            item = requests.get(timeout=poll_s)
        except queue.Empty:
            if os.getppid() != parent_pid:
                return
            continue
        if item is None:
            return
        yield item


@contextmanager
def idle_priority():
    """Run the block under SCHED_IDLE (Linux): the thread gets a core only when nothing else wants it, so that
    optional work (the map's background steps) never delays the odometry, even beside niceness-0 load. Where the
    policy is missing or refused, the block runs at the thread's own priority."""
    policy = getattr(os, "SCHED_IDLE", None)
    try:
        if policy is None:
            raise OSError("no SCHED_IDLE")
        os.sched_setscheduler(0, policy, os.sched_param(0))
    except OSError:
        yield
        return
    try:
        yield
    finally:
        try:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        except OSError:
            pass


class ChildProcess:
    """``target(*args, requests, results)`` in a spawned daemonic process (never a fork of a process with DDS
    threads). :meth:`reply` waits for the next result while the child lives; :meth:`stop` then :meth:`join` end it
    within a bound."""

    def __init__(self, target: Callable, args: tuple, name: str) -> None:
        import multiprocessing

        ctx = multiprocessing.get_context("spawn")
        self.name = name
        self.requests, self.results = ctx.Queue(), ctx.Queue()
        self.proc = ctx.Process(target=target, args=(*args, self.requests, self.results), name=name, daemon=True)
        self.proc.start()
        self.stopping = False

    def put(self, request: object) -> None:
        self.requests.put(request)

    @property
    def alive(self) -> bool:
        return self.proc.is_alive()

    def reply(self) -> tuple[str, object] | None:
        """The child's next ``(kind, payload)``; ``("error", ...)`` when it has exited; None once stopping."""
        while not self.stopping:
            try:
                return self.results.get(timeout=0.2)
            except queue.Empty:
                if not self.proc.is_alive():
                    return ("error", f"{self.name} process exited (code {self.proc.exitcode})")
        return None

    def poll(self) -> tuple[str, object] | None:
        """A result the child sent unasked, if one is there (never waits)."""
        try:
            return self.results.get_nowait()
        except (queue.Empty, OSError, ValueError):
            return None

    def stop(self) -> None:
        """Ask the child to stop (after the request it is on); :meth:`reply` returns None from now on."""
        self.stopping = True
        try:
            self.requests.put(None)
        except (OSError, ValueError):
            pass

    def join(self, timeout_s: float) -> None:
        """Wait up to ``timeout_s`` for the child to finish, then terminate it; close the queues."""
        self.proc.join(timeout=timeout_s)
        if self.proc.is_alive():
            self.proc.terminate()
            self.proc.join(timeout=0.5)
        for q in (self.requests, self.results):
            q.cancel_join_thread()
            q.close()
