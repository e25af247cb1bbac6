"""The inbox's quiet items: they wake the main thread only once as many are in as it expects."""

from __future__ import annotations

import math
import threading

from swarm.runtime import STOP, Inbox


def _waiter(inbox: Inbox, timeout: float) -> tuple[threading.Thread, list]:
    got: list = []
    t = threading.Thread(target=lambda: got.append(inbox.get(timeout)))
    t.start()
    return t, got


def test_quiet_items_wake_only_when_the_expected_count_is_in():
    inbox = Inbox()
    inbox.expect(3)
    t, got = _waiter(inbox, 30.0)
    inbox.put_quiet("cmd", 1)
    inbox.put_quiet("cmd", 2)
    t.join(0.2)
    assert t.is_alive() and not got  # two of three: still asleep
    inbox.put_quiet("cmd", 3)
    t.join(30.0)
    assert got == [("cmd", 1)]
    # the rest without waiting, in order, then nothing
    assert [inbox.get(0), inbox.get(0), inbox.get(0)] == [("cmd", 2), ("cmd", 3), None]


def test_other_items_and_the_timeout_still_end_a_wait():
    inbox = Inbox()
    inbox.expect(math.inf)
    inbox.put_quiet("update", "a")  # taken first once awake, but wakes nobody
    t, got = _waiter(inbox, 30.0)
    t.join(30.0)
    assert got == [("update", "a")]  # already in: no wait at all
    t, got = _waiter(inbox, 30.0)
    inbox.put(STOP)
    t.join(30.0)
    assert got == [(STOP, None)]
    inbox.put_quiet("update", "b")
    assert inbox.get(0.05) == ("update", "b")
    assert inbox.get(0.05) is None  # the wake-ups it left are skipped
    inbox.put_quiet("update", "c")
    inbox.put_quiet("update", "d")
    assert inbox.take_quiet() == [("update", "c"), ("update", "d")]
    assert inbox.get(0) is None
