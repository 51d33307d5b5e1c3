"""The channel's step as pure calls, shared by batch mode and the channel process.

``begin(t, positions)`` -> UL grants; ``uplink(t, packets, late)`` -> delivered UL packets and
the agents the cloud may answer; ``downlink(t, packets, late, scores)`` -> delivered DL packets.

DL grants come in one of two orders. By default the channel grants the top ``C_DL`` UL-delivered
agents by instantaneous DL SNR right after the UL, and the cloud answers only those. With
``defer_dl`` (a cloud controller that allocates, e.g. ``hybrid``) every UL-delivered agent is a
candidate the cloud may answer; the cloud returns one score per agent with its DL batch and the
channel grants the top ``C_DL`` by those scores (the same grant rule, ``AirInterface.dl_grants``)
and drops the DL packets of the agents it did not grant. The
FBL draws use one seeded generator in a fixed number of draws per step whatever arrives, so the
channel process (deadlines off) reproduces batch mode exactly; a packet that misses its
deadline is counted as ``lost_deadline`` and never as an FBL loss.

An exchange (the paper's c~_i) is attempted for each UL-granted agent and succeeds when its UL
and then its DL are delivered.
"""
from __future__ import annotations

import numpy as np

from services.mapf import rng as streams
from services.mapf.grid import Grid
from services.mapf.fov import fov_peers
from services.radio.config import RadioConfig

from .air import AirInterface


class ChannelCore:
    def __init__(self, grid: Grid, cfg, hidden_dim: int = 0, defer_dl: bool = False):
        self.grid = grid
        self.defer_dl = bool(defer_dl)
        self.fov = int(cfg.fov)
        overrides = dict(cfg.radio or {})
        # Scheduling sizes follow what the edges really send: controllers without recurrent
        # state carry no hidden vectors (the FBL draw always charges the real bytes anyway).
        overrides.setdefault("hidden_dim", int(hidden_dim))
        # Scheduling sizes follow the UL content; a config not yet validated (``ul_content`` None, the
        # controller's default, which validation resolves) is scheduled as the paper's UL.
        overrides["ul_content"] = getattr(cfg, "ul_content", None) or "paper"
        radio = RadioConfig(**overrides)
        self.radio = radio
        self.air = AirInterface(grid, radio, cfg.scheduler, float(cfg.rch), int(cfg.agents), int(cfg.seed),
                                ideal=cfg.channel == "ideal", fov=self.fov)
        self.rng = np.random.default_rng([int(cfg.seed), streams.CHANNEL])
        self.n = int(cfg.agents)
        self._totals = {"ul": _zero(), "dl": _zero()}
        self._bits = {"ul": 0, "dl": 0}  # bits of the packets put on the air (what the FBL draw charged)
        self._reset_step()

    def _reset_step(self) -> None:
        self._step = {"ul": _zero(), "dl": _zero(), "exchanges": _zero()}
        self._rec_grants: dict = {}
        self._rec_out: dict = {}

    # -------------------------------------------------------------- phases
    def begin(self, t: int, positions: np.ndarray):
        self._reset_step()
        self.t = t
        self.positions = np.asarray(positions, np.int64)
        ptr, peers = fov_peers(self.grid, self.positions, self.fov)
        self.grants = self.air.grants(t, self.positions, ptr, peers, self.rng)
        self.ul_ids = np.flatnonzero(self.grants.rbs > 0)
        self._rec_grants = {"ul_ids": self.ul_ids.tolist(), "ul_rbs": self.grants.rbs[self.ul_ids].tolist(),
                            "ul_snr_db": np.round(self.grants.snr_db[self.ul_ids], 2).tolist()}
        return self.ul_ids, self.grants.rbs[self.ul_ids]

    def uplink(self, t: int, packets: dict[int, bytes], late: set[int] | None = None):
        late = late or set()
        g = self.grants
        ids = self.ul_ids
        bits = np.zeros(self.n, np.int64)
        for i in ids.tolist():
            if i in packets:
                bits[i] = 8 * len(packets[i])
        res = self.air.uplink(g, self.rng, bits)  # fixed draws whatever arrived
        ok = res.delivered[ids]
        delivered = {}
        for i, good in zip(ids.tolist(), ok.tolist()):
            s = self._step["ul"]
            if i not in packets:
                continue  # the edge sent nothing (dead process): no attempt on the air
            s["attempted"] += 1
            self._bits["ul"] += 8 * len(packets[i])
            if i in late:
                s["lost_deadline"] += 1
            elif good:
                s["delivered"] += 1
                delivered[i] = packets[i]
            else:
                s["lost_fbl"] += 1
        ul_mask = np.zeros(self.n, bool)
        ul_mask[list(delivered)] = True
        self._ul_mask = ul_mask
        if self.defer_dl:
            self.dl = None
            answer = np.flatnonzero(ul_mask)  # candidates: the cloud's scores decide the grant
        else:
            self.dl = self.air.dl_grants(g, ul_mask, None)
            answer = np.flatnonzero(self.dl.rbs > 0)
        self.answer = answer
        self._ul_attempts = {i for i in ids.tolist() if i in packets}
        self._ul_fail_deadline = {i for i in self._ul_attempts if i in late}
        self._ul_fail_fbl = self._ul_attempts - self._ul_fail_deadline - set(delivered)
        self._rec_grants["dl_ids"] = answer.tolist()
        self._rec_out = {"ul_delivered": sorted(delivered), "ul_lost_fbl": sorted(self._ul_fail_fbl),
                         "ul_lost_deadline": sorted(self._ul_fail_deadline)}
        return delivered, answer

    def uplink_late(self, packets: dict[int, bytes]) -> int:
        """UL packets of this step that reached the channel only after :meth:`uplink` (its UL
        window had closed): attempts lost to the deadline. Called before :meth:`downlink`, which
        makes the step's exchange counts. The FBL draws are not touched (a fixed number per
        step). Returns how many were counted (granted agents not already counted)."""
        granted = set(self.ul_ids.tolist())
        s = self._step["ul"]
        n = 0
        for i, b in packets.items():
            if i not in granted or i in self._ul_attempts:
                continue
            s["attempted"] += 1
            s["lost_deadline"] += 1
            self._bits["ul"] += 8 * len(b)
            self._ul_attempts.add(i)
            self._ul_fail_deadline.add(i)
            n += 1
        if n:
            self._rec_out["ul_lost_deadline"] = sorted(self._ul_fail_deadline)
        return n

    def downlink(self, t: int, packets: dict[int, bytes] | None, late: set[int] | None = None,
                 scores=None) -> dict[int, bytes]:
        """``packets`` None: the cloud's DL batch never arrived in time (every DL lost to the deadline).
        ``scores`` (N,): with ``defer_dl``, the cloud's DL scores (None: rank by DL SNR)."""
        late = set(late or ())
        if self.defer_dl:
            self.dl = self.air.dl_grants(self.grants, self._ul_mask, scores)
            self.answer = np.flatnonzero(self.dl.rbs > 0)
            self._rec_grants["dl_ids"] = self.answer.tolist()
        answer = self.answer
        pk = packets or {}
        bits = np.array(self.dl.bits, np.int64)
        for i in answer.tolist():
            if i in pk:
                bits[i] = 8 * len(pk[i])
        ok = self.air.downlink(self.dl, bits, self.rng).delivered[answer]
        delivered = {}
        s = self._step["dl"]
        lost_deadline = set(self._ul_fail_deadline)
        lost_fbl = set(self._ul_fail_fbl)
        for i, good in zip(answer.tolist(), np.asarray(ok).tolist()):
            s["attempted"] += 1
            if i in pk:
                self._bits["dl"] += 8 * len(pk[i])
            if packets is None or i not in pk or i in late:
                s["lost_deadline"] += 1
                lost_deadline.add(i)
            elif good:
                s["delivered"] += 1
                delivered[i] = pk[i]
            else:
                s["lost_fbl"] += 1
                lost_fbl.add(i)
        ex = self._step["exchanges"]
        ex["attempted"] = len(self._ul_attempts)
        ex["delivered"] = len(delivered)
        ex["lost_deadline"] = len(lost_deadline)
        ex["lost_fbl"] = len(lost_fbl)
        # UL delivered but not answered (DL budget) is neither: counted as not granted a DL.
        ex["not_answered"] = ex["attempted"] - ex["delivered"] - ex["lost_deadline"] - ex["lost_fbl"]
        for k in ("ul", "dl"):
            for kk, v in self._step[k].items():
                self._totals[k][kk] += v
        self._rec_out.update({"dl_delivered": sorted(delivered), "dl_lost_fbl": sorted(lost_fbl - self._ul_fail_fbl),
                              "dl_lost_deadline": sorted(lost_deadline - self._ul_fail_deadline)})
        return delivered

    # -------------------------------------------------------------- accounting
    def step_counts(self) -> dict:
        return self._step

    def step_record(self) -> tuple[dict, dict]:
        return self._rec_grants, self._rec_out

    def uplink_after_step(self, packets: dict[int, bytes]) -> int:
        """UL packets of an earlier step that reached the channel only after that step closed (its
        DLs sent, its counts out): attempts lost to the deadline, in the run's totals only."""
        s = self._totals["ul"]
        s["attempted"] += len(packets)
        s["lost_deadline"] += len(packets)
        self._bits["ul"] += 8 * sum(len(b) for b in packets.values())
        return len(packets)

    def link_totals(self) -> dict:
        """Per link: the packet counts, the bits put on the air, bits per packet and the FBL loss
        rate, so runs at the same r_ch say what channel each controller faced (a UL that carries
        hidden states is ~12x the bits of a position-only UL, and loses more)."""
        out = {"n_per_rb": int(self.radio.rb_channel_uses), "blocklength": self.radio.blocklength}
        for k in ("ul", "dl"):
            t = dict(self._totals[k])
            sent = self._bits[k]
            t["bits"] = int(sent)
            t["bits_per_packet"] = round(sent / t["attempted"], 1) if t["attempted"] else 0.0
            t["fbl_loss"] = round(t["lost_fbl"] / t["attempted"], 4) if t["attempted"] else 0.0
            out[k] = t
        return out


def _zero() -> dict:
    return {"attempted": 0, "delivered": 0, "lost_fbl": 0, "lost_deadline": 0}
