"""The robot's outbox: sequence numbers, acknowledgements, resends and overflow, by hand."""

from robots.outbox import Outbox


def sent(outbox: Outbox, n: int) -> list[int]:
    """Number and keep `n` batches, the payload of batch k being b"k"."""
    seqs = [outbox.number() for _ in range(n)]
    for seq in seqs:
        outbox.keep(seq, str(seq).encode())
    return seqs


def test_batches_are_numbered_from_one_and_kept_until_acknowledged():
    box = Outbox(robot=0, max_unacked=10)
    assert sent(box, 3) == [1, 2, 3] and list(box.unacked) == [1, 2, 3]
    box.take_acks(((1, 3), (0, 2)))  # robot 1's acknowledgement is not this robot's
    assert box.acked == 2 and list(box.unacked) == [3]
    box.take_acks(((0, 1),))  # an older one changes nothing
    assert box.acked == 2 and list(box.unacked) == [3]
    box.take_acks(((0, 3),))
    assert box.acked == 3 and not box.unacked


def test_an_acknowledgement_of_a_number_not_used_yet_is_ignored():
    box = Outbox(robot=0, max_unacked=10)
    sent(box, 2)
    box.take_acks(((0, 9),))  # forged, or of an earlier life: this life has not sent 9
    assert box.acked == 0 and list(box.unacked) == [1, 2] and box.seq == 2
    assert box.number() == 3  # nor does it make the robot skip numbers


def test_a_restarted_q_service_gets_again_what_its_checkpoint_lacks():
    box = Outbox(robot=0, max_unacked=10)
    sent(box, 4)
    box.take_acks(((0, 1),))
    # The Q service comes back from a checkpoint that holds batch 2: its table says so.
    box.take_acks(((0, 2),))
    puts = []

    def put(payload: bytes) -> bool:
        puts.append(payload)
        return payload != b"3"  # an injected fault drops batch 3

    box.resend(put)
    assert puts == [b"3", b"4"] and box.resends == 1
    assert list(box.unacked) == [3, 4]  # still kept until acknowledged
    box.take_acks(((0, 4),))
    assert not box.unacked


def test_beyond_max_unacked_a_new_batch_takes_no_number_and_is_counted():
    """Numbers stay contiguous and within max_unacked of the last acknowledged one, the window
    the Q service accepts (qserver.merge.QService.window)."""
    box = Outbox(robot=0, max_unacked=2)
    sent(box, 2)
    assert box.number() is None and box.number() is None
    assert list(box.unacked) == [1, 2] and box.dropped_overflow == 2 and box.seq == 2
    box.take_acks(((0, 1),))
    assert box.number() == 3 and box.number() is None and box.dropped_overflow == 3
    box.resend(lambda p: True)
    assert box.resends == 1  # batch 2; batch 3 was numbered but not kept by this test


def test_sequence_numbers_follow_the_acknowledgements_of_the_table_pulled_on_resume():
    fresh = Outbox(robot=2, max_unacked=10)  # a robot restarted without its journal
    fresh.take_acks(((1, 40), (2, 7)), resume=True)
    assert fresh.seq == 7 and fresh.acked == 7 and fresh.number() == 8
    # Without `resume` (a delta's acknowledgements) the same table moves nothing.
    other = Outbox(robot=2, max_unacked=10)
    other.take_acks(((2, 7),))
    assert other.seq == 0 and other.acked == 0 and other.number() == 1


def test_a_resumed_robot_resends_its_journaled_batches_the_table_lacks():
    box = Outbox(robot=0, max_unacked=10)
    box.resume(5, [(3, b"3"), (5, b"5")], resends=2, dropped_overflow=1)  # batch 4 was lost
    box.take_acks(((0, 3),), resume=True)
    assert box.seq == 5 and box.acked == 3 and list(box.unacked) == [5]
    box.resend(lambda p: True)
    assert box.resends == 3 and box.dropped_overflow == 1 and box.number() == 6
