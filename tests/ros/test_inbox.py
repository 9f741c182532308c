"""DropOldestInbox: bounded, drops the oldest when full (counted), pending includes the item in flight, close wakes
a waiting worker."""
from __future__ import annotations

import threading
import time

from genie4d_ros.inbox import DropOldestInbox


def test_full_inbox_drops_the_oldest_and_counts_it() -> None:
    box: DropOldestInbox[int] = DropOldestInbox(2)
    assert box.put(1) is None and box.put(2) is None
    assert box.put(3) == 1 and box.dropped == 1 and box.received == 3 and len(box) == 2
    assert box.get(0.1) == 2 and box.pending == 2  # one waiting + one in flight
    box.done()
    assert box.pending == 1 and box.get(0.1) == 3 and box.get(0.05) is None


def test_close_wakes_a_waiting_worker() -> None:
    box: DropOldestInbox[int] = DropOldestInbox(1)
    got = []
    t = threading.Thread(target=lambda: got.append(box.get(10.0)))
    t.start()
    time.sleep(0.1)
    t0 = time.monotonic()
    box.close()
    t.join(timeout=2)
    assert got == [None] and time.monotonic() - t0 < 1.0
    box.put(5)
    assert box.get(1.0) is None  # closed: nothing is handed out any more
