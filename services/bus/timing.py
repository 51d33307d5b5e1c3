"""Service-mode step timing: one control step of ``tpkt`` seconds split into windows.

Relative to the step start ``t0`` (when the world publishes observations):

====================  =====================  ===============================================
deadline              default (x tpkt)       a message later than this is lost (counted)
====================  =====================  ===============================================
d2d at the edge       ``d2d`` = 0.20         FOV peers' hidden states heard after it: zeros in
                                             the UL (d2d misses); the UL goes out then, with
                                             the rest of the UL window to reach the channel
UL at the channel     ``ul`` = 0.30          UL packets (arrival + air time) after it
DL plan at channel    ``cloud`` = 0.60       the cloud's DL batch after it: every DL lost
DL at the edge        ``dl`` = 0.80          DL packets (arrival + air time) after it
intent at the world   ``intent`` = 0.95      a missing intent is "stay"
====================  =====================  ===============================================

Air time: every UL and DL packet is delivered ``air_s`` (the radio slot, the FBL codeword
duration) after it was handed to the channel. With ``lockstep`` there are no deadlines: every
stage waits for all the inputs it expects from live processes.

Time dilation (``dilation`` = K, docs/scale.md "Time dilation"): the emulated clock runs K times
slower than wall time. Every wall-clock wait and deadline above is stretched by K (a step lasts
K x ``tpkt`` of wall time), and whether a message met its deadline is decided on the emulated
clock: each message carries ``emu_s``, the emulated time (seconds since the step's start) at
which it was sent; it arrives at ``emu_s + wall transit / K`` (+ ``air_s`` on the air), and a
role's own work moves its clock on by the CPU time that work took (:class:`EmuClock`), whatever
the wall time was. ``dilation=None``: no emulated clock, deadlines on wall time (as before).

Adaptive dilation (``time_dilation`` "auto"): K may change from one step to the next
(:class:`DilationGovernor`, run by the world). Step t's K travels in its messages (``dilation``
in ``obs``, ``state``, ``goals`` and the channel's delivered UL), and each role judges step t
with :meth:`StepTiming.at` that K. The emulated outcome does not depend on K (compute is CPU
time, transits are divided by K); K only decides how wide the wall windows are.
"""
from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, replace


@dataclass(frozen=True)
class StepTiming:
    tpkt: float = 0.1
    d2d: float = 0.20
    ul: float = 0.30
    cloud: float = 0.60
    dl: float = 0.80
    intent: float = 0.95
    air_s: float = 1e-3
    lockstep: bool = False
    dilation: float | None = None  # K (>0): emulated clock K x slower than wall; None: wall time

    @property
    def k(self) -> float:
        """Wall seconds per emulated second (1.0 without dilation)."""
        return float(self.dilation) if self.dilation is not None else 1.0

    @property
    def emulated(self) -> bool:
        """Whether deadlines are decided on the emulated clock (CPU-time accounting)."""
        return self.dilation is not None and not self.lockstep

    @property
    def period_ns(self) -> int:
        """One step in wall nanoseconds."""
        return int(self.tpkt * self.k * 1e9)

    def at(self, dilation) -> "StepTiming":
        """This timing at the step's K (adaptive dilation: K carried by the step's messages); self
        without dilation or where the message carries none."""
        if self.dilation is None or dilation is None or dilation == self.dilation:
            return self
        try:
            k = float(dilation)
        except (TypeError, ValueError):
            return self  # (a malformed K in a message: the role's own K, as without one)
        return replace(self, dilation=k) if 0 < k < math.inf else self

    def wall_load(self, t0_ns: int, at_ns: int, emu_s: float, which: str) -> float:
        """How much of a deadline's emulated slack the wall clock used up: ``(w - e) / (d - e)``
        with ``w`` the wall time since ``t0`` and ``e`` the emulated time, both as shares of the
        step, ``d`` the deadline's share. 1 means the message met the wall window's end while it
        was on time on the emulated clock (a dilation miss); a message already late on the
        emulated clock (a real miss, whatever K) counts 0: a wider window would not save it."""
        d, e = getattr(self, which), emu_s / self.tpkt
        if e >= d:
            return 0.0
        w = (at_ns - t0_ns) / 1e9 / (self.tpkt * self.k)
        return max(0.0, (w - e) / (d - e))

    def deadline_ns(self, t0_ns: int, which: str) -> int | None:
        """The wall-clock deadline of ``which`` (stretched by K under dilation); None in lockstep."""
        if self.lockstep:
            return None
        return t0_ns + int(getattr(self, which) * self.tpkt * self.k * 1e9)

    def deadline_s(self, which: str) -> float:
        """The emulated deadline of ``which``, in seconds after the step's start."""
        return getattr(self, which) * self.tpkt

    def arrival_s(self, emu_s: float, sent_ns: int, recv_ns: int) -> float:
        """The emulated arrival of a message sent at emulated ``emu_s`` (wall ``sent_ns``) and
        received at wall ``recv_ns``: its bus transport charged as wall latency / K."""
        return float(emu_s) + max(0, recv_ns - sent_ns) / 1e9 / self.k

    def arrival_of(self, msg: dict, recv_ns: int) -> float:
        """:meth:`arrival_s` of a received message: its sender's ``emu_s`` and ``sent_ns``, its
        transport ending where the router passed it on (``_bus_ns``, services/bus/node.py
        ``router_ns``; else ``recv_ns``)."""
        recv = int(msg.get("_bus_ns", recv_ns))
        return self.arrival_s(float(msg.get("emu_s", 0.0)), int(msg.get("sent_ns", recv)), recv)

    def on_time(self, arrival_s: float, which: str) -> bool:
        return arrival_s <= self.deadline_s(which) + 1e-9

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("tpkt", "d2d", "ul", "cloud", "dl", "intent", "air_s", "lockstep",
                                              "dilation")}


class DilationGovernor:
    """Adaptive K for ``time_dilation`` "auto" (docs/scale.md "Adaptive dilation"). Fed each
    step's worst :meth:`StepTiming.wall_load` over every role that reports one, it returns the
    next step's K:

    - a load above :data:`RAISE` raises K at once so that that load would have been
      :data:`TARGET` (the wall share of a fan-out scales as 1/K), never above ``cap``;
    - :data:`CALM_STEPS` steps in a row below :data:`CALM` lower K by :data:`FALL`, never below
      ``floor`` (the K auto started from).

    A pure function of the loads it was fed (no clock): two runs fed the same loads pick the same
    K's. K is a multiple of ``step``."""

    RAISE = 0.7
    TARGET = 0.45
    CALM = 0.3
    CALM_STEPS = 50
    FALL = 0.7
    COLD_START = 2.0  # step 0's K, as a multiple of the floor (every process runs its first step cold)

    def __init__(self, floor: float, cap: float, step: float = 0.5):
        self.floor, self.cap, self.step = float(floor), max(float(floor), float(cap)), float(step)
        self.k = self.floor
        self.calm: deque[float] = deque(maxlen=self.CALM_STEPS)
        self.raised = self.lowered = 0

    def _round(self, k: float, up: bool) -> float:
        q = k / self.step
        q = math.ceil(q - 1e-9) if up else math.floor(q + 1e-9)
        return min(self.cap, max(self.floor, q * self.step))

    def cold_start(self) -> float:
        """Step 0's K: :data:`COLD_START` times the floor (within the cap). Its first-step work (the
        first goals' fields, each key's first message) is not judged against a warm step's wall
        window; K decides no result, so a wider step 0 costs one step of wall time and nothing else."""
        return self._round(self.floor * self.COLD_START, up=True)

    def update(self, load: float) -> float:
        load = float(load) if load == load else 1.0  # (a NaN load is treated as a full window)
        if load > self.RAISE:
            k = self._round(self.k * load / self.TARGET, up=True)
            if k > self.k:
                self.k, self.raised = k, self.raised + 1
            self.calm.clear()
            return self.k
        self.calm.append(load)
        if len(self.calm) == self.CALM_STEPS and max(self.calm) < self.CALM and self.k > self.floor:
            k = self._round(self.k * self.FALL, up=False)
            if k < self.k:
                self.k, self.lowered = k, self.lowered + 1
            self.calm.clear()
        return self.k


class EmuClock:
    """One role's emulated clock within a step (seconds since the step's start): it waits for
    what arrives (:meth:`arrive`) and moves on by the CPU time of its own work (:meth:`charge`,
    or :meth:`work` around the work). Also sums the work's CPU and wall time, the contention
    figures of the run's timing report (wall / CPU > 1: the work waited for a core)."""

    __slots__ = ("now", "cpu_s", "wall_s", "t")

    def __init__(self):
        self.now = 0.0
        self.cpu_s = 0.0
        self.wall_s = 0.0
        self.t: int | None = None

    def begin(self, t: int, at_s: float, tpkt: float) -> None:
        """Step ``t``'s clock starts when its first input arrives (``at_s``), or when this role
        finished the step before, if that was later (a role works one step at a time)."""
        carry = self.now - (t - self.t) * tpkt if self.t is not None else 0.0
        self.now, self.t = max(float(at_s), carry), t

    def arrive(self, at_s: float) -> float:
        self.now = max(self.now, float(at_s))
        return self.now

    def charge(self, cpu_s: float, wall_s: float = 0.0) -> None:
        self.now += cpu_s
        self.cpu_s += cpu_s
        self.wall_s += wall_s

    def work(self) -> "_Work":
        return _Work(self)


class _Work:
    __slots__ = ("clock", "c0", "w0", "cpu_s")

    def __init__(self, clock: EmuClock):
        self.clock = clock

    def __enter__(self):
        self.c0, self.w0 = time.thread_time(), time.perf_counter()
        return self

    def __exit__(self, *exc):
        self.cpu_s = time.thread_time() - self.c0
        self.clock.charge(self.cpu_s, time.perf_counter() - self.w0)
        return False


SPIN_S = 0.002


def sleep_until(ns: int) -> None:
    """Sleep, then spin the last ``SPIN_S``: a loaded 2-core box wakes a sleeper up to ~1 ms
    late, which would be charged to every step's budget."""
    while True:
        d = (ns - time.time_ns()) / 1e9
        if d <= 0:
            return
        if d > SPIN_S:
            time.sleep(min(d - SPIN_S, 0.05))
