"""The per-step MAC + PHY: one pure component used by batch mode and the service-mode channel.

One control step, in this order (service mode calls the same four methods)::

    g  = air.grants(t, positions, peer_ptr, peers, rng)   # channel state + UL grants
    ul = air.uplink(g, rng)                                # FBL drops of the granted UL packets
    d  = air.dl_grants(g, ul.delivered, scores)            # DL grants (cloud answers who it heard)
    dl = air.downlink(d, bits, rng)                        # FBL drops of the DL packets

**Randomness** comes only from the passed ``numpy.random.Generator`` and in a fixed number of
draws per step, independent of outcomes, scheduler and ``ideal``: ``grants`` draws ``N``
uniforms (scheduler tie-breaks / ``random-k``), then ``N`` UL and ``N`` DL fading gains
(standard exponentials: Rayleigh block fading, i.i.d. per step and per link direction);
``uplink`` and ``downlink`` draw ``N`` uniforms each (the Bernoulli outcomes). So service
mode, calling the same methods with the same generator, reproduces batch mode exactly, and
two runs that differ only in the scheduler see the same fading (common random numbers).

**Bits**: a UL packet carries the sender, its FOV peers (``peer_ptr`` CSR counts) and, if
``hidden_dim > 0``, everyone's quantized hidden state; its size is the real encoded size
(:mod:`services.radio.messages`). DL bits default to the real size of a DL bundle for the
receiver and its FOV peers; pass the actual encoded sizes to :meth:`downlink` when known.

**Outcome model**: a granted packet on ``m`` RBs is delivered with probability
``q = 1 - p_loss(gamma_inst, bits, m n)`` (``Bernoulli(q)``, the paper's ``c~ ~ Bern(c q)``);
``ideal=True`` delivers every granted packet (``--channel ideal``), budgets still apply.

**Connected agents** (the paper's ``c~_i(t) = 1``): agent ``i``'s own UL packet was delivered
*and* its DL packet was delivered, in the same step. Peers reported inside someone else's UL
refresh the cloud's picture but are not connected. By default DL is granted only to agents
whose UL was delivered (``dl_requires_ul=True``), so ``connected = dl.delivered``; with
``dl_requires_ul=False`` the allocator may answer any agent, and ``connected`` is still the
AND of both deliveries (:meth:`StepResult.connected`).

**Budgets**: ``K_o = round(rch N)`` senders at most; ``C_UL``/``C_DL`` RBs per step
(``RadioConfig.c_ul``/``c_dl``, default ``K_o``). For ``topk-snr`` the same ``K_o`` agents get
UL and DL: DL goes to the UL-delivered agents, up to ``C_DL``, ranked by the allocator's score
(default: instantaneous DL SNR).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from services.mapf.grid import Grid
from services.radio.config import RadioConfig, RadioConfigError, check_num_agents, check_rch
from services.radio.fbl import fbl_success, linear_to_db
from services.radio.messages import dl_bits_table, ul_bits_table
from services.radio.snr_field import SnrField

from .schedulers import SchedContext, make_dl_allocator, make_scheduler


@dataclass(frozen=True)
class UlGrants:
    """Channel state and UL grants of one step (all arrays ``(N,)``)."""

    t: int
    rbs: np.ndarray  # int64 RBs granted (0: no grant)
    snr: np.ndarray  # float64 instantaneous UL SNR, linear
    dl_snr: np.ndarray  # float64 instantaneous DL SNR of this step, linear
    bits: np.ndarray  # int64 UL bits of each agent's packet (charged where granted)
    peer_counts: np.ndarray  # int64 FOV peers per agent
    n_total: np.ndarray  # int64 channel uses granted (rbs * n)
    p_success: np.ndarray  # float64 delivery probability (0 where not granted)

    @property
    def granted(self) -> np.ndarray:
        return self.rbs > 0

    @property
    def snr_db(self) -> np.ndarray:
        return linear_to_db(self.snr)

    @property
    def attempted(self) -> int:
        return int((self.rbs > 0).sum())


@dataclass(frozen=True)
class DlGrants:
    t: int
    rbs: np.ndarray  # int64 DL RBs (0: no DL)
    snr: np.ndarray  # float64 instantaneous DL SNR, linear
    bits: np.ndarray  # int64 default DL bits (receiver + FOV peers bundle)
    ul_delivered: np.ndarray  # bool, the UL outcome the grants were made from

    @property
    def granted(self) -> np.ndarray:
        return self.rbs > 0


@dataclass(frozen=True)
class LinkResult:
    """Outcome of one direction in one step."""

    delivered: np.ndarray  # (N,) bool
    p_success: np.ndarray  # (N,) float64 delivery probability (0 where not granted)
    attempted: int
    delivered_count: int
    lost_fbl: int

    def counts(self, prefix: str) -> dict[str, int]:
        return {f"{prefix}_attempted": self.attempted, f"{prefix}_delivered": self.delivered_count,
                f"{prefix}_lost_fbl": self.lost_fbl}


@dataclass(frozen=True)
class StepResult:
    ul_grants: UlGrants
    ul: LinkResult
    dl_grants: DlGrants
    dl: LinkResult

    @property
    def connected(self) -> np.ndarray:
        """The paper's ``c~_i``: own UL delivered and DL delivered this step."""
        return self.ul.delivered & self.dl.delivered

    def counts(self) -> dict[str, int]:
        return {**self.ul.counts("ul"), **self.dl.counts("dl")}


class AirInterface:
    """Radio map + scheduler + FBL drops for ``num_agents`` agents on ``grid`` (see module doc).

    ``seed`` fixes the run's static shadowing; per-step randomness comes from the generator
    passed to each method. ``field`` may pass a prebuilt :class:`SnrField` (same grid/config).
    """

    def __init__(self, grid: Grid, radio_config: RadioConfig | None = None, scheduler_name: str = "topk-snr",
                 rch: float = 0.25, num_agents: int = 1, seed: int = 0, ideal: bool = False, fov: int = 7,
                 dl_allocator: str = "top-score", dl_requires_ul: bool = True, field: SnrField | None = None):
        cfg = (radio_config or RadioConfig()).validate()
        self.config = cfg
        self.grid = grid
        self.num_agents = check_num_agents(num_agents)
        self.rch = check_rch(rch)
        if isinstance(fov, bool) or not isinstance(fov, (int, np.integer)) or fov < 1 or fov % 2 == 0:
            raise RadioConfigError(f"fov: must be an odd integer >= 1, got {fov!r}")
        self.fov = int(fov)
        self.ideal = bool(ideal)
        self.dl_requires_ul = bool(dl_requires_ul)
        self.field = field if field is not None else SnrField(grid, cfg, seed)
        self.k, self.c_ul, self.c_dl = cfg.budgets(self.num_agents, self.rch)
        self.n_rb = cfg.rb_channel_uses
        self.scheduler = make_scheduler(scheduler_name, grid, cfg, self.num_agents, self.fov)
        self.scheduler_name = scheduler_name
        self.dl_allocator = make_dl_allocator(dl_allocator)
        self._ul_table = ul_bits_table(self.fov * self.fov - 1, cfg.hidden_dim, cfg.ul_content)
        self._dl_table = dl_bits_table(self.fov * self.fov - 1, cfg.dl_payload)

    # ------------------------------------------------------------------ helpers
    def _check_positions(self, positions) -> np.ndarray:
        pos = np.asarray(positions, dtype=np.int64)
        if pos.shape != (self.num_agents,):
            raise RadioConfigError(f"positions: expected ({self.num_agents},) flat cells, got shape {pos.shape}")
        if pos.size and (pos.min() < 0 or pos.max() >= self.grid.size):
            raise RadioConfigError("positions: a flat cell is outside the map")
        return pos

    def _lookup(self, table: np.ndarray, counts: np.ndarray, direction: str) -> np.ndarray:
        if counts.size and counts.max() >= table.shape[0]:
            if direction == "ul":
                table = ul_bits_table(int(counts.max()), self.config.hidden_dim, self.config.ul_content)
            else:
                table = dl_bits_table(int(counts.max()), self.config.dl_payload)
        return table[counts]

    def ul_bits(self, peer_counts) -> np.ndarray:
        """UL bits for senders with ``peer_counts`` FOV peers (the real encoded size)."""
        return self._lookup(self._ul_table, np.asarray(peer_counts, dtype=np.int64), "ul")

    def dl_bits(self, peer_counts) -> np.ndarray:
        return self._lookup(self._dl_table, np.asarray(peer_counts, dtype=np.int64), "dl")

    # ------------------------------------------------------------------ the step
    def grants(self, t: int, positions, peer_ptr, peers, rng: np.random.Generator,
               weights: np.ndarray | None = None) -> UlGrants:
        """Draw this step's channel state and grant the UL. ``positions`` (N,) flat cells;
        ``peer_ptr`` (N+1,) CSR offsets of FOV peers (``peers`` is not needed for sizes and may
        be None); ``weights`` optionally overrides the risk-centre weights of ``submodular-ul``."""
        pos = self._check_positions(positions)
        n = self.num_agents
        ptr = np.asarray(peer_ptr, dtype=np.int64)
        if ptr.shape != (n + 1,):
            raise RadioConfigError(f"peer_ptr: expected ({n + 1},) CSR offsets, got shape {ptr.shape}")
        counts = np.diff(ptr)
        if counts.size and counts.min() < 0:
            raise RadioConfigError("peer_ptr: offsets must be nondecreasing")
        u_sched = rng.random(n)
        g_ul = rng.standard_exponential(n)
        g_dl = rng.standard_exponential(n)
        snr = self.field.instantaneous(pos, g_ul, "ul")
        dl_snr = self.field.instantaneous(pos, g_dl, "dl")
        bits = self.ul_bits(counts)
        ctx = SchedContext(int(t), pos, snr, bits, self.n_rb, self.k, self.c_ul, u_sched,
                           self.config.log_term, weights)
        rbs = np.asarray(self.scheduler.schedule(ctx), dtype=np.int64)
        if rbs.shape != (n,) or rbs.min(initial=0) < 0 or rbs.sum() > self.c_ul or (rbs > 0).sum() > self.k:
            raise AssertionError(f"scheduler {self.scheduler_name} broke its budget")  # never: a bug
        n_total = rbs * self.n_rb
        if self.ideal:
            p = (rbs > 0).astype(np.float64)
        else:
            p = np.where(rbs > 0, fbl_success(snr, bits, n_total, self.config.log_term), 0.0)
        return UlGrants(int(t), rbs, snr, dl_snr, bits, counts, n_total, p)

    def uplink(self, grants: UlGrants, rng: np.random.Generator, bits=None) -> LinkResult:
        """Deliver or drop the granted UL packets (draws N uniforms). ``bits``: (N,) actual
        encoded sizes of the packets sent (service mode and batch pass the real bytes); None
        charges the table size the grants were made with."""
        u = rng.random(self.num_agents)
        if bits is None:
            return _outcome(grants.rbs > 0, grants.p_success, u)
        granted = grants.rbs > 0
        b = np.broadcast_to(np.asarray(bits, dtype=np.int64), granted.shape)
        if self.ideal:
            p = granted.astype(np.float64)
        else:
            p = np.where(granted, fbl_success(grants.snr, np.maximum(b, 1), grants.n_total, self.config.log_term), 0.0)
        return _outcome(granted, p, u)

    def dl_grants(self, grants: UlGrants, ul_delivered, scores=None) -> DlGrants:
        """DL grants: eligible = UL delivered (unless ``dl_requires_ul=False``), ranked by
        ``scores`` (N,) (default: instantaneous DL SNR), top ``C_DL`` RBs."""
        n = self.num_agents
        ul_del = np.asarray(ul_delivered, dtype=bool)
        if ul_del.shape != (n,):
            raise RadioConfigError(f"ul_delivered: expected ({n},) bools, got shape {ul_del.shape}")
        eligible = ul_del if self.dl_requires_ul else np.ones(n, bool)
        s = grants.dl_snr if scores is None else np.asarray(scores, dtype=np.float64)
        if s.shape != (n,):
            raise RadioConfigError(f"scores: expected ({n},) DL scores, got shape {s.shape}")
        rbs = np.asarray(self.dl_allocator.allocate(s, eligible, self.c_dl), dtype=np.int64)
        if rbs.sum() > self.c_dl or np.any((rbs > 0) & ~eligible):
            raise AssertionError("DL allocator broke its budget")  # never: a bug
        return DlGrants(grants.t, rbs, grants.dl_snr, self.dl_bits(grants.peer_counts), ul_del)

    def downlink(self, dl_grants: DlGrants, bits=None, rng: np.random.Generator | None = None) -> LinkResult:
        """Deliver or drop the DL packets (draws N uniforms). ``bits``: (N,) or scalar actual DL
        sizes; None uses the bundle size for each receiver's FOV (``dl_grants.bits``)."""
        if rng is None:
            raise RadioConfigError("rng: downlink needs the step's generator")
        u = rng.random(self.num_agents)
        granted = dl_grants.rbs > 0
        b = dl_grants.bits if bits is None else np.broadcast_to(np.asarray(bits, dtype=np.int64), granted.shape)
        if self.ideal:
            p = granted.astype(np.float64)
        else:
            p = np.where(granted, fbl_success(dl_grants.snr, b, dl_grants.rbs * self.n_rb, self.config.log_term), 0.0)
        return _outcome(granted, p, u)

    def step(self, t: int, positions, peer_ptr, peers, rng: np.random.Generator, scores=None,
             dl_bits=None, weights=None) -> StepResult:
        """All four phases at once (batch mode); ``scores`` may be a callable ``(UlGrants,
        LinkResult) -> (N,)`` when the DL scores depend on what the UL delivered."""
        g = self.grants(t, positions, peer_ptr, peers, rng, weights)
        ul = self.uplink(g, rng)
        s = scores(g, ul) if callable(scores) else scores
        d = self.dl_grants(g, ul.delivered, s)
        dl = self.downlink(d, dl_bits, rng)
        return StepResult(g, ul, d, dl)


def _outcome(granted: np.ndarray, p: np.ndarray, u: np.ndarray) -> LinkResult:
    delivered = granted & (u < p)
    att = int(granted.sum())
    dc = int(delivered.sum())
    return LinkResult(delivered, p, att, dc, att - dc)


def fov_peers(grid: Grid, positions, fov: int = 7) -> tuple[np.ndarray, np.ndarray]:
    """CSR lists of the other agents inside each agent's ``fov x fov`` window (agents on
    distinct cells): ``(peer_ptr (N+1,), peers)``, peers in row-major window order."""
    pos = np.asarray(positions, dtype=np.int64)
    n = pos.shape[0]
    occ = np.full(grid.size, -1, np.int64)
    occ[pos] = np.arange(n)
    r = fov // 2
    dr, dc = np.mgrid[-r:r + 1, -r:r + 1]
    rr = pos[:, None] // grid.width + dr.ravel()[None, :]
    cc = pos[:, None] % grid.width + dc.ravel()[None, :]
    ok = (rr >= 0) & (rr < grid.height) & (cc >= 0) & (cc < grid.width)
    who = np.where(ok, occ[np.where(ok, rr * grid.width + cc, 0)], -1)
    who = np.where(who == np.arange(n)[:, None], -1, who)
    mask = who >= 0
    ptr = np.zeros(n + 1, np.int64)
    np.cumsum(mask.sum(axis=1), out=ptr[1:])
    return ptr, who[mask]
