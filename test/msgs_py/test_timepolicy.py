"""The time policy's gate (docs/reliability.md, "Time policy"): verdicts, the reference only
moving on accept, the resync after consecutive older stamps, and reset."""

from __future__ import annotations

from v2x_msgs_py.core.timepolicy import NS_PER_S, StampGate, StampPolicy, Verdict, expired_stamps

S = NS_PER_S


def test_future_duplicate_backwards_and_accept() -> None:
    g = StampGate(StampPolicy(future_horizon_s=1.0, resync_after=3))
    assert g.check(5 * S, now_ns=5 * S).verdict is Verdict.ACCEPT
    g.accept(5 * S)
    far = g.check(7 * S, now_ns=5 * S)
    assert far.verdict is Verdict.FUTURE and far.rejected and "2 s ahead of the node clock" in far.reason
    assert g.check(6 * S, now_ns=5 * S).verdict is Verdict.ACCEPT  # exactly at the horizon
    assert g.check(7 * S, now_ns=None).verdict is Verdict.ACCEPT  # clock not started: not judged
    assert g.reference_ns == 5 * S  # checking never moves the reference
    dup = g.check(5 * S, now_ns=5 * S)
    assert dup.verdict is Verdict.DUPLICATE and "stamp_ns=5000000000 duplicates" in dup.reason
    back = g.check(4 * S, now_ns=5 * S)
    assert back.verdict is Verdict.BACKWARDS and "1 s before the last processed stamp 5000000000" in back.reason


def test_resync_after_consecutive_increasing_older_stamps() -> None:
    g = StampGate(StampPolicy(resync_after=3))
    g.accept(100 * S)
    verdicts = [g.check(s, None).verdict for s in (1 * S, 1 * S, 2 * S, 2 * S)]  # two exchanges, both halves
    assert verdicts == [Verdict.BACKWARDS] * 4
    assert g.check(3 * S, None).verdict is Verdict.RESYNC
    g.reset()
    assert g.reference_ns is None and g.check(3 * S, None).verdict is Verdict.ACCEPT


def test_a_lone_old_stamp_does_not_resync_and_an_accept_clears_the_candidates() -> None:
    g = StampGate(StampPolicy(resync_after=2))
    g.accept(100 * S)
    assert g.check(50 * S, None).verdict is Verdict.BACKWARDS
    assert g.check(40 * S, None).verdict is Verdict.BACKWARDS  # not increasing: a new candidate run
    g.accept(101 * S)
    assert g.check(60 * S, None).verdict is Verdict.BACKWARDS  # cleared by the accept
    assert g.check(61 * S, None).verdict is Verdict.RESYNC


def test_expired_stamps_flush_everything_up_to_the_newest_expired_in_buffer_order() -> None:
    """A pairing buffer gives up on every stamp up to the newest that waited longer than the
    timeout (an older one never waits on after a newer one gave up); nothing expired: nothing."""
    t = NS_PER_S
    arrived = {30: 5 * t, 10: 1 * t, 20: 4 * t, 40: 9 * t}  # stamp -> arrival (buffer order)
    # at 10 s the stamps have waited 5, 9, 6 and 1 s
    assert expired_stamps(arrived, 10 * t, 9.0) == []  # waited exactly 9 s is not over 9 s
    assert expired_stamps(arrived, 10 * t, 8.0) == [10]
    assert expired_stamps(arrived, 10 * t, 5.5) == [10, 20]  # 20 gave up: 10 with it, in buffer order
    assert expired_stamps(arrived, 10 * t, 4.5) == [30, 10, 20]  # 30 expired: everything older goes
    assert expired_stamps(arrived, 20 * t, 0.5) == [30, 10, 20, 40]
    assert expired_stamps({}, 20 * t, 0.5) == []
