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
"""
from __future__ import annotations

import time
from dataclasses import dataclass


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

    def deadline_ns(self, t0_ns: int, which: str) -> int | None:
        if self.lockstep:
            return None
        return t0_ns + int(getattr(self, which) * self.tpkt * 1e9)

    def to_dict(self) -> dict:
        return {k: getattr(self, k) for k in ("tpkt", "d2d", "ul", "cloud", "dl", "intent", "air_s", "lockstep")}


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
