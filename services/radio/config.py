"""Every radio parameter in one validated dataclass.

Defaults (reasons in docs/radio.md, "Radio defaults"):

==================  =============  ===================================================
field               default        meaning
==================  =============  ===================================================
preset              inh-office     3GPP TR 38.901 InH-Office (or umi-street-canyon)
f0_ghz              3.5            carrier frequency (GHz)
cell_size_m         1.0            edge of one grid cell (m)
ap                  None           AP cell (row, col); None = map centre (H//2, W//2),
                                   or the free cell nearest to it (Euclidean, ties:
                                   smallest flat index) if the centre is an obstacle
d_min_m             1.0            distances are clipped below at this (m)
b_rb_hz             1.44e6         bandwidth of one RB (Hz): a 4-PRB subchannel at 30 kHz
eta                 0.75           share of the RB's resource elements carrying data
t_slot_s            1e-3           air time of one packet on one RB (s): the paper's
                                   T_pkt in n = eta * B_RB * T_pkt. It is NOT the control
                                   period (service mode's step duration), which only has
                                   to hold the UL and DL subframes.
                                   n = 0.75 * 1.44e6 * 1e-3 = 1080 channel uses per RB.
blocklength         slot           n's duration: "slot" = t_slot_s (ours, above);
                                   "tpkt" = the paper's literal n = eta * B_RB * T_pkt
                                   with T_pkt the control step (t_pkt_s): 108,000 at
                                   T_pkt = 100 ms. It changes n (the FBL loss) only; the
                                   air time service mode charges stays t_slot_s.
t_pkt_s             0.1            the control step for blocklength "tpkt" (a run sets it
                                   from its --tpkt)
nf_db               7.0            receiver noise figure (dB), both directions
p_tx_ul_dbm         -10.0          robot transmit power per RB (dBm)
p_tx_dl_dbm         -5.0           AP transmit power per RB (dBm)
c_ul, c_dl          None           RB budgets per step; None = K_o = round(r_ch * N)
                                   (the paper's K_o orthogonal channels); c_dl None
                                   follows dl_budget; c_dl may not exceed C_UL
dl_budget           k_o            how C_DL is set when c_dl is None: "k_o" (C_DL = K_o,
                                   every existing controller, paper-literal) or
                                   "binding" (C_DL = min(K_o, round(dl_share * N)):
                                   below K_o whenever r_ch > dl_share)
dl_share            0.25           DL RBs per agent under dl_budget "binding" (0.25:
                                   C_DL < K_o at r_ch >= 0.5)
ul_content          paper          what a UL carries (set from the run's ul_content):
                                   paper | intents | positions (docs/radio.md)
shadowing           True           static log-normal shadowing per run (seeded),
                                   spatially correlated (preset correlation distances)
fading              True           per-step Rayleigh block fading, |h|^2 ~ Exp(1)
log_term            False          add log2(n)/(2n) to the normal approximation
target_reliability  0.99           MCS selection / RB demand: p_success >= this
hidden_dim          128            d_h of the hidden states the UL carries (0: none)
dl_payload          logits         DL carries int8 logits (residual / override) or actions
max_rbs_per_sender  4              most RBs the bitrate-aware assignment gives one sender
==================  =============  ===================================================
"""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass, fields

import numpy as np

from .pathloss import PathLossModel, get_preset


BLOCKLENGTHS = ("slot", "tpkt")
DL_BUDGETS = ("k_o", "binding")
UL_CONTENTS = ("paper", "intents", "positions")  # services.radio.messages.UL_CONTENTS


class RadioConfigError(ValueError):
    """An invalid radio parameter; the one-line message names the field."""


@dataclass(frozen=True)
class RadioConfig:
    preset: str = "inh-office"
    f0_ghz: float = 3.5
    cell_size_m: float = 1.0
    ap: tuple[int, int] | None = None
    d_min_m: float = 1.0
    b_rb_hz: float = 1.44e6
    eta: float = 0.75
    t_slot_s: float = 1e-3
    blocklength: str = "slot"
    t_pkt_s: float = 0.1
    nf_db: float = 7.0
    p_tx_ul_dbm: float = -10.0
    p_tx_dl_dbm: float = -5.0
    c_ul: int | None = None
    c_dl: int | None = None
    shadowing: bool = True
    fading: bool = True
    log_term: bool = False
    target_reliability: float = 0.99
    hidden_dim: int = 128
    dl_payload: str = "logits"
    dl_budget: str = "k_o"
    dl_share: float = 0.25
    ul_content: str = "paper"
    max_rbs_per_sender: int = 4

    def __post_init__(self) -> None:
        self.validate()

    # ------------------------------------------------------------------ validation
    def validate(self) -> "RadioConfig":
        def finite(name: str, lo: float | None = None, hi: float | None = None, lo_open: bool = True) -> None:
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, (int, float, np.integer, np.floating)) or not math.isfinite(v):
                raise RadioConfigError(f"{name}: must be a finite number, got {v!r}")
            if lo is not None and (v <= lo if lo_open else v < lo):
                raise RadioConfigError(f"{name}: must be {'>' if lo_open else '>='} {lo:g}, got {v!r}")
            if hi is not None and v > hi:
                raise RadioConfigError(f"{name}: must be <= {hi:g}, got {v!r}")

        try:
            get_preset(self.preset)
        except KeyError:
            raise RadioConfigError(f"preset: unknown path-loss preset {self.preset!r} "
                                   f"(inh-office, umi-street-canyon)") from None
        finite("f0_ghz", 0.0, 100.0)
        finite("cell_size_m", 0.0)
        finite("d_min_m", 0.0)
        finite("b_rb_hz", 0.0)
        finite("eta", 0.0, 1.0)
        finite("t_slot_s", 0.0)
        finite("t_pkt_s", 0.0)
        if self.blocklength not in BLOCKLENGTHS:
            raise RadioConfigError(f"blocklength: must be one of {', '.join(BLOCKLENGTHS)}, got {self.blocklength!r}")
        finite("nf_db", 0.0, lo_open=False)
        finite("p_tx_ul_dbm")
        finite("p_tx_dl_dbm")
        if self.rb_channel_uses < 1:
            what = "t_slot_s" if self.blocklength == "slot" else "t_pkt_s"
            raise RadioConfigError(f"{what}: blocklength n = eta * b_rb_hz * {what} = "
                                   f"{self.eta * self.b_rb_hz * self.codeword_s:g} must be >= 1 channel use")
        for name in ("c_ul", "c_dl"):
            v = getattr(self, name)
            if v is not None and (isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < 0):
                raise RadioConfigError(f"{name}: RB budget must be an integer >= 0 or None, got {v!r}")
        finite("target_reliability", 0.0, 1.0)
        if self.target_reliability >= 1.0:
            raise RadioConfigError(f"target_reliability: must be < 1, got {self.target_reliability!r}")
        if isinstance(self.hidden_dim, bool) or not isinstance(self.hidden_dim, (int, np.integer)) \
                or not 0 <= self.hidden_dim <= 0xFFFF:
            raise RadioConfigError(f"hidden_dim: must be an integer in [0, 65535], got {self.hidden_dim!r}")
        if self.dl_payload not in ("logits", "actions"):
            raise RadioConfigError(f"dl_payload: must be 'logits' or 'actions', got {self.dl_payload!r}")
        if self.dl_budget not in DL_BUDGETS:
            raise RadioConfigError(f"dl_budget: must be one of {', '.join(DL_BUDGETS)}, got {self.dl_budget!r}")
        finite("dl_share", 0.0, 1.0, lo_open=False)
        if self.ul_content not in UL_CONTENTS:
            raise RadioConfigError(f"ul_content: must be one of {', '.join(UL_CONTENTS)}, got {self.ul_content!r}")
        if isinstance(self.max_rbs_per_sender, bool) or not isinstance(self.max_rbs_per_sender, (int, np.integer)) \
                or self.max_rbs_per_sender < 1:
            raise RadioConfigError(f"max_rbs_per_sender: must be an integer >= 1, got {self.max_rbs_per_sender!r}")
        for name in ("shadowing", "fading", "log_term"):
            if not isinstance(getattr(self, name), (bool, np.bool_)):
                raise RadioConfigError(f"{name}: must be true or false, got {getattr(self, name)!r}")
        if self.ap is not None:
            try:
                r, c = self.ap
                if int(r) != r or int(c) != c:
                    raise ValueError
            except (TypeError, ValueError):
                raise RadioConfigError(f"ap: must be (row, col) integers or None, got {self.ap!r}") from None
        return self

    # ------------------------------------------------------------------ derived
    @property
    def model(self) -> PathLossModel:
        return get_preset(self.preset)

    @property
    def codeword_s(self) -> float:
        """The duration n is counted over: ``t_slot_s``, or the control step with blocklength "tpkt"."""
        return self.t_pkt_s if self.blocklength == "tpkt" else self.t_slot_s

    @property
    def rb_channel_uses(self) -> int:
        """``n = eta * B_RB * T`` complex channel uses per RB (floored to an integer), ``T`` =
        :attr:`codeword_s`."""
        return int(math.floor(self.eta * self.b_rb_hz * self.codeword_s + 1e-9))

    def budgets(self, num_agents: int, rch: float) -> tuple[int, int, int]:
        """``(K_o, C_UL, C_DL)`` for ``num_agents`` and channel ratio ``rch``:
        ``K_o = round(rch * N)`` senders; budgets default to ``K_o`` RBs, C_DL under
        ``dl_budget="binding"`` to ``min(K_o, round(dl_share * N))``."""
        rch = check_rch(rch)
        n = check_num_agents(num_agents)
        k = int(round(rch * n))
        c_ul = k if self.c_ul is None else int(self.c_ul)
        if self.c_dl is not None:
            c_dl = int(self.c_dl)
        elif self.dl_budget == "binding":
            c_dl = min(k, int(round(float(self.dl_share) * n)))
        else:
            c_dl = k
        return k, c_ul, c_dl

    def resolve_ap(self, obstacles: np.ndarray) -> tuple[int, int]:
        """The AP cell on a map: the configured one (checked: inside and free) or the default."""
        h, w = obstacles.shape
        if self.ap is not None:
            r, c = int(self.ap[0]), int(self.ap[1])
            if not (0 <= r < h and 0 <= c < w):
                raise RadioConfigError(f"ap: ({r}, {c}) is outside the {h}x{w} map")
            if obstacles[r, c]:
                raise RadioConfigError(f"ap: ({r}, {c}) is an obstacle cell")
            return r, c
        r0, c0 = h // 2, w // 2
        if not obstacles[r0, c0]:
            return r0, c0
        free = np.flatnonzero(~obstacles.ravel())
        if free.size == 0:
            raise RadioConfigError("ap: the map has no free cell for the access point")
        rr, cc = np.divmod(free, w)
        d2 = (rr - r0) ** 2 + (cc - c0) ** 2
        best = free[int(np.argmin(d2))]  # argmin returns the first (smallest flat index) on ties
        return int(best // w), int(best % w)

    def to_dict(self) -> dict:
        d = asdict(self)
        if d["ap"] is not None:
            d["ap"] = [int(d["ap"][0]), int(d["ap"][1])]
        return d

    @classmethod
    def from_dict(cls, d: dict) -> "RadioConfig":
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise RadioConfigError(f"{unknown[0]}: unknown radio parameter")
        d = dict(d)
        if d.get("ap") is not None:
            try:
                d["ap"] = (d["ap"][0], d["ap"][1])
            except (TypeError, IndexError, KeyError):
                raise RadioConfigError(f"ap: must be (row, col) or None, got {d['ap']!r}") from None
        return cls(**d)


def check_rch(rch) -> float:
    if isinstance(rch, bool) or not isinstance(rch, (int, float, np.integer, np.floating)) \
            or not math.isfinite(rch) or not 0.0 <= rch <= 1.0:
        raise RadioConfigError(f"rch: channel ratio must be in [0, 1], got {rch!r}")
    return float(rch)


def check_num_agents(n) -> int:
    if isinstance(n, bool) or not isinstance(n, (int, np.integer)) or n < 1 or n > 0xFFFF:
        raise RadioConfigError(f"num_agents: must be an integer in [1, 65535], got {n!r}")
    return int(n)
