"""The robot's batches on their way to the Q service: numbered, kept until acknowledged, resent.

Pure: no zenoh. The learner numbers its batches here; the adapter in robots/node.py keeps the
encoded ones, publishes, resends and journals them.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Callable, Iterable


class Outbox:
    """Sequence numbers and the batches the Q service has not acknowledged yet.

    A batch is resent until acknowledged (the service merges each sequence number once), so a
    Q service that restarts from its checkpoint loses nothing. At most `max_unacked` batches
    wait for acknowledgement: a new one beyond them is dropped before it takes a number, and
    counted, so a service gone for good costs bounded memory, and sequence numbers stay
    contiguous and within `max_unacked` of the last acknowledged (the Q service refuses any
    further ahead, as no honest robot sends them).
    """

    def __init__(self, robot: int, max_unacked: int) -> None:
        self.robot = robot
        self.max_unacked = max_unacked
        self.seq = 0
        """Sequence number of the last non-empty batch numbered."""
        self.acked = 0
        """The highest sequence number the Q service acknowledged."""
        self.unacked: OrderedDict[int, bytes] = OrderedDict()
        """Encoded batches by sequence number, oldest first, until acknowledged."""
        self.dropped_overflow = 0
        self.resends = 0

    def number(self) -> int | None:
        """The sequence number of a new non-empty batch, or None (counted in `dropped_overflow`)
        while `max_unacked` numbered batches wait for acknowledgement."""
        if self.seq - self.acked >= self.max_unacked:
            self.dropped_overflow += 1
            return None
        self.seq += 1
        return self.seq

    def keep(self, seq: int, payload: bytes) -> None:
        """Hold batch `seq` (encoded) until it is acknowledged."""
        self.unacked[seq] = payload

    def take_acks(self, acks: Iterable[tuple[int, int]], resume: bool = False) -> None:
        """Forget the batches acknowledged (robot, seq); with `resume` (the table pulled before
        the robot announced itself) also continue the sequence numbers an earlier life used.
        Only then: a forged acknowledgement in a delta must not make the robot skip numbers,
        nor acknowledge a number it has not used."""
        for robot, seq in acks:
            if robot != self.robot:
                continue
            if resume:
                self.seq = max(self.seq, seq)
            if seq > self.acked and seq <= self.seq:
                self.acked = seq
                while self.unacked and next(iter(self.unacked)) <= seq:
                    self.unacked.popitem(last=False)

    def resend(self, put: Callable[[bytes], bool]) -> None:
        """Put every unacknowledged batch again, oldest first (the Q service came back);
        `put` says whether it went (an injected fault may drop it), counted in `resends`."""
        for payload in self.unacked.values():
            if put(payload):
                self.resends += 1

    def resume(
        self, seq: int, batches: Iterable[tuple[int, bytes]], resends: int, dropped_overflow: int
    ) -> None:
        """Continue an earlier life of the robot: its last sequence number, its counters, and
        the batches it journaled (seq, payload), kept for a resend until acknowledged."""
        self.seq = seq
        self.resends = resends
        self.dropped_overflow = dropped_overflow
        for number, payload in batches:
            self.unacked[number] = payload
