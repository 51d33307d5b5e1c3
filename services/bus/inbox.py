"""One step inbox for a role loop: messages by kind and step, purged as steps pass, waits that
end at a deadline, and late messages counted.

Every role (world, channel, edge, cloud) hears messages tagged with the control step ``t`` they
belong to, and each needs the same four things: hold a message that came before its step began,
hand over one for the step now open, drop and count one for a step already closed, and wait for
what the step expects until a deadline (in lockstep, with no deadline, until it comes).

Steps: :meth:`StepInbox.begin` opens step ``t`` and purges everything held for an earlier step;
:meth:`StepInbox.close` ends it. A message for step ``t`` is, by :meth:`StepInbox.put`:

- ``FUTURE`` (``t`` is later than the last step begun): held until that step begins;
- ``CURRENT`` (``t`` is the open step): handed back to the caller to act on now, or held too
  (``hold_current``: a role whose main thread takes the step's messages stage by stage);
- ``LATE`` (an earlier step, or this one after it closed): dropped and counted (``late``).

The inbox takes no lock: a role fed on zenoh's callback thread calls it under the lock it already
holds around its step (the edge, the world's intents); a role whose main thread pumps its queue
needs none (the channel, the cloud). The clock is a parameter, so deadlines can be tested
without sleeping.
"""
from __future__ import annotations

import time
from typing import Callable

FUTURE, CURRENT, LATE = "future", "current", "late"

POLL_S = 0.05
"""Longest single wait: whatever a wait waits for (liveliness, a quit, a message that is not the
inbox's) is re-checked at least this often."""


class StepInbox:
    def __init__(self, hold_current: bool = False, clock_ns: Callable[[], int] = time.time_ns):
        self.hold_current = hold_current
        self.clock_ns = clock_ns
        self.step = -1  # the last step begun
        self.open = False  # whether it is still open
        self.late: dict[str, int] = {}  # kind -> messages dropped for a closed step
        self.unused: dict[str, int] = {}  # kind -> messages held for a step that passed without taking them
        self._held: dict[tuple[str, int], list] = {}

    # ------------------------------------------------------------ steps
    def newer(self, t: int) -> bool:
        """Whether step ``t`` is later than the last step begun (one that may still begin)."""
        return t > self.step

    def begin(self, t: int) -> None:
        """Open step ``t``: every message held for an earlier step is dropped (not late: it came
        in time for the inbox, but its step ended without taking it; counted in ``unused``)."""
        self.step, self.open = t, True
        for key in [key for key in self._held if key[1] < t]:
            self.unused[key[0]] = self.unused.get(key[0], 0) + len(self._held.pop(key))

    def close(self) -> None:
        """End the open step: later messages for it are late."""
        self.open = False

    # ------------------------------------------------------------ messages
    def classify(self, t: int) -> str:
        if t > self.step:
            return FUTURE
        if t == self.step and self.open:
            return CURRENT
        return LATE

    def put(self, kind: str, t: int, item) -> str:
        """File ``item`` (a message, or whatever the role keeps of it) of ``kind`` for step ``t``;
        returns its class (module docstring): held when ``FUTURE`` (or ``CURRENT`` with
        ``hold_current``), counted when ``LATE``."""
        where = self.classify(t)
        if where == FUTURE or (where == CURRENT and self.hold_current):
            self._held.setdefault((kind, t), []).append(item)
        elif where == LATE:
            self.count_late(kind)
        return where

    def hold(self, kind: str, t: int, item) -> None:
        """Keep ``item`` for step ``t`` whatever its class (the caller has decided)."""
        self._held.setdefault((kind, t), []).append(item)

    def count_late(self, kind: str) -> None:
        self.late[kind] = self.late.get(kind, 0) + 1

    @property
    def late_total(self) -> int:
        return sum(self.late.values())

    def take(self, kind: str, t: int):
        """The first held item of ``kind`` for step ``t`` (removed), or None."""
        lst = self._held.get((kind, t))
        if not lst:
            return None
        item = lst.pop(0)
        if not lst:
            del self._held[(kind, t)]
        return item

    def take_all(self, kind: str, t: int) -> list:
        """Every held item of ``kind`` for step ``t``, in arrival order (removed)."""
        return self._held.pop((kind, t), [])

    def earliest(self, kind: str) -> int | None:
        """The earliest step not yet begun with an item of ``kind`` held, or None."""
        ts = [t for (k, t) in self._held if k == kind and t > self.step]
        return min(ts) if ts else None

    def ready(self, *kinds: str) -> list[int]:
        """Steps not yet begun that hold an item of every one of ``kinds``, earliest first."""
        ts = {t for (k, t) in self._held if k == kinds[0] and t > self.step}
        return sorted(t for t in ts if all((k, t) in self._held for k in kinds[1:]))

    def held(self) -> dict[tuple[str, int], int]:
        """(kind, step) -> how many items are held (for tests and diagnostics)."""
        return {key: len(lst) for key, lst in self._held.items()}

    # ------------------------------------------------------------ time
    def remaining_s(self, deadline_ns: int | None, poll_s: float = POLL_S) -> float:
        """Seconds until ``deadline_ns`` (0.0 once it passed); None (lockstep: no deadline):
        ``poll_s``, the slice to wait before looking again."""
        if deadline_ns is None:
            return poll_s
        return max(0.0, (deadline_ns - self.clock_ns()) / 1e9)

    def wait_until(self, deadline_ns: int | None, done: Callable[[], bool], wait: Callable[[float], object],
                   poll_s: float = POLL_S) -> bool:
        """Wait until ``done()`` or the deadline (None: until ``done()``). ``wait(s)`` blocks for
        news for at most ``s`` seconds (pumps a queue into this inbox, waits on a condition or an
        event); it is called with at most ``poll_s``, so ``done`` is re-checked that often.
        Returns whether ``done()`` held (False: the deadline passed first)."""
        while not done():
            left = self.remaining_s(deadline_ns, poll_s)
            if left == 0.0:
                return False
            wait(min(left, poll_s))
        return True
