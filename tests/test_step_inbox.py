"""The step inbox every role loop shares: buffering by kind and step, purging, late counts and
waits that end at a deadline, on a fake clock (no sleeping)."""
from __future__ import annotations

import pytest

from services.bus.inbox import CURRENT, FUTURE, LATE, POLL_S, StepInbox
from services.bus.schemas import REQUIRED, Kind


class FakeClock:
    """Wall-clock ns that only moves when a wait waits."""

    def __init__(self, now_ns: int = 1_000_000_000):
        self.now_ns = now_ns
        self.waits: list[float] = []

    def __call__(self) -> int:
        return self.now_ns

    def wait(self, s: float) -> None:
        self.waits.append(s)
        self.now_ns += int(round(s * 1e9))


def test_messages_for_a_later_step_are_held_until_it_begins():
    box = StepInbox()
    assert box.put(Kind.GRANTS, 3, "g3") == FUTURE
    assert box.put(Kind.DL, 3, "dl3a") == FUTURE
    assert box.put(Kind.DL, 3, "dl3b") == FUTURE
    assert box.put(Kind.GRANTS, 4, "g4") == FUTURE
    assert box.held() == {(Kind.GRANTS, 3): 1, (Kind.DL, 3): 2, (Kind.GRANTS, 4): 1}
    box.begin(3)
    assert box.take(Kind.GRANTS, 3) == "g3" and box.take(Kind.GRANTS, 3) is None
    assert box.take_all(Kind.DL, 3) == ["dl3a", "dl3b"]  # arrival order
    assert box.take_all(Kind.DL, 3) == []
    assert box.held() == {(Kind.GRANTS, 4): 1} and box.late_total == 0


def test_the_open_step_hands_its_messages_over_and_a_closed_step_counts_them_late():
    box = StepInbox()
    box.begin(5)
    assert box.put(Kind.GRANTS, 5, "g") == CURRENT
    assert box.held() == {}  # handed back to the caller, not kept
    box.close()
    assert box.put(Kind.DL, 5, "dl") == LATE  # its step closed
    assert box.put(Kind.DL, 4, "old") == LATE
    assert box.put(Kind.GRANTS, 2, "older") == LATE
    assert box.late == {Kind.DL: 2, Kind.GRANTS: 1} and box.late_total == 3
    assert box.held() == {}
    assert box.put(Kind.DL, 6, "next") == FUTURE  # a later step is never late


def test_before_any_step_everything_from_step_zero_on_is_held():
    box = StepInbox()
    assert box.step == -1 and not box.open
    assert box.put(Kind.INTENT, 0, "i0") == FUTURE
    assert box.newer(0) and not box.newer(-1)


def test_hold_current_keeps_the_open_steps_messages_for_the_main_thread():
    box = StepInbox(hold_current=True)
    box.begin(2)
    assert box.put(Kind.ULB, 2, "a") == CURRENT
    assert box.put(Kind.ULB, 2, "b") == CURRENT
    assert box.take(Kind.ULB, 2) == "a" and box.take(Kind.ULB, 2) == "b" and box.take(Kind.ULB, 2) is None
    assert box.put(Kind.ULB, 1, "late") == LATE and box.late_total == 1


def test_beginning_a_step_purges_every_earlier_step_uncounted():
    box = StepInbox(hold_current=True)
    for t in (1, 2, 3):
        box.put(Kind.ULB, t, f"u{t}")
        box.put(Kind.DLTX, t, f"d{t}")
    box.begin(3)
    assert box.held() == {(Kind.ULB, 3): 1, (Kind.DLTX, 3): 1}
    assert box.late_total == 0  # purged messages were on time; their step just never took them
    assert box.unused == {Kind.ULB: 2, Kind.DLTX: 2}
    assert box.step == 3 and box.open and not box.newer(3) and box.newer(4)


def test_a_repeated_observation_is_not_newer():
    box = StepInbox()
    box.begin(7)
    box.close()
    assert not box.newer(7) and not box.newer(6)
    box.count_late(Kind.OBS)
    assert box.late == {Kind.OBS: 1}


def test_earliest_and_ready_only_look_at_steps_not_yet_begun():
    box = StepInbox(hold_current=True)
    box.put(Kind.STATE, 4, "s4")
    box.put(Kind.STATE, 2, "s2")
    assert box.earliest(Kind.STATE) == 2 and box.earliest(Kind.ULB) is None
    box.begin(2)
    box.take(Kind.STATE, 2)
    box.put(Kind.STATE, 2, "dup")  # the open step's: held, but no longer "next"
    assert box.earliest(Kind.STATE) == 4
    for t, kinds in ((5, (Kind.ULRX, Kind.GOALS)), (3, (Kind.GOALS, Kind.ULRX)), (6, (Kind.GOALS,))):
        for k in kinds:
            box.put(k, t, f"{k}{t}")
    assert box.ready(Kind.ULRX, Kind.GOALS) == [3, 5]  # 6 has no ulrx yet
    box.begin(5)
    assert box.ready(Kind.ULRX, Kind.GOALS) == []


def test_remaining_is_measured_on_the_inbox_clock():
    clock = FakeClock()
    box = StepInbox(clock_ns=clock)
    assert box.remaining_s(clock.now_ns + 30_000_000) == pytest.approx(0.03)
    assert box.remaining_s(clock.now_ns - 1) == 0.0
    assert box.remaining_s(None) == POLL_S  # lockstep: look again after one slice
    assert box.remaining_s(None, 0.5) == 0.5


def test_a_wait_gives_up_exactly_at_its_deadline_in_slices():
    clock = FakeClock()
    box = StepInbox(clock_ns=clock)
    deadline = clock.now_ns + 120_000_000  # 120 ms: two full slices and a 20 ms rest
    assert box.wait_until(deadline, lambda: False, clock.wait) is False
    assert clock.waits == pytest.approx([0.05, 0.05, 0.02])
    assert clock.now_ns == deadline


def test_a_wait_ends_as_soon_as_its_condition_holds():
    clock = FakeClock()
    box = StepInbox(clock_ns=clock)
    arrives = clock.now_ns + 70_000_000

    def pump(s: float) -> None:  # a message comes 70 ms in
        clock.wait(s)
        if clock.now_ns >= arrives:
            box.put(Kind.ULB, 0, "batch")

    assert box.wait_until(clock.now_ns + 200_000_000, lambda: box.take(Kind.ULB, 0) is not None, pump)
    assert clock.waits == pytest.approx([0.05, 0.05])
    assert box.wait_until(clock.now_ns - 1, lambda: True, pump)  # already done: no wait, even past the deadline
    assert len(clock.waits) == 2


def test_a_wait_without_deadline_waits_until_done():
    clock = FakeClock()
    box = StepInbox(clock_ns=clock)
    calls = []
    assert box.wait_until(None, lambda: len(calls) >= 40, lambda s: (calls.append(s), clock.wait(s)))
    assert len(calls) == 40 and set(calls) == {POLL_S}


def test_every_wire_kind_has_a_name():
    names = {v for k, v in vars(Kind).items() if k.isupper()}
    assert names == set(REQUIRED)
