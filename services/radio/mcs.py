"""An MCS table and link adaptation on top of the FBL model.

The table is 3GPP TS 38.214 Table 5.2.2.1-2 (4-bit CQI table 1: QPSK to 64QAM); its
spectral efficiency is the code rate in information bits per complex channel use. Link
adaptation picks, for an SNR and a blocklength, the highest-rate entry whose FBL loss meets
the target reliability; :func:`rbs_needed` turns that into the smallest RB count that carries
a packet (the scheduler's RB demand). The packet's actual loss is still the FBL formula at
``R = bits / n_total`` (the paper's model); padding up to the MCS transport block is not charged.
"""
from __future__ import annotations

import numpy as np

from .fbl import fbl_loss

# (modulation order Qm, code rate x 1024, spectral efficiency)
MCS_TABLE = np.array([
    (2, 78, 0.1523), (2, 120, 0.2344), (2, 193, 0.3770), (2, 308, 0.6016), (2, 449, 0.8770),
    (2, 602, 1.1758), (4, 378, 1.4766), (4, 490, 1.9141), (4, 616, 2.4063), (6, 466, 2.7305),
    (6, 567, 3.3223), (6, 666, 3.9023), (6, 772, 4.5234), (6, 873, 5.1152), (6, 948, 5.5547),
], dtype=[("qm", "i4"), ("rate1024", "i4"), ("efficiency", "f8")])
EFFICIENCY = MCS_TABLE["efficiency"].copy()
EFFICIENCY.setflags(write=False)


def select_mcs(snr_linear, n_total, target_reliability: float = 0.99, log_term: bool = False) -> np.ndarray:
    """Index of the highest-rate MCS entry with ``p_loss(gamma, R n, n) <= 1 - target`` at each
    (SNR, blocklength) pair (broadcast); -1 where even the lowest entry misses the target."""
    g = np.asarray(snr_linear, dtype=np.float64)[..., None]
    n = np.asarray(n_total, dtype=np.float64)[..., None]
    ok = fbl_loss(g, EFFICIENCY * n, n, log_term) <= (1.0 - target_reliability)
    # entries are sorted by efficiency; loss grows with rate, so ok is a prefix
    idx = ok.sum(axis=-1) - 1
    return idx.astype(np.int64)


def mcs_rate(idx) -> np.ndarray:
    """Spectral efficiency of entries ``idx`` (0 for -1)."""
    idx = np.asarray(idx, dtype=np.int64)
    return np.where(idx >= 0, EFFICIENCY[np.maximum(idx, 0)], 0.0)


def rbs_needed(snr_linear, bits, n_per_rb: int, target_reliability: float = 0.99, max_rbs: int = 4,
               log_term: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Smallest ``m`` in ``1..max_rbs`` whose selected MCS carries ``bits`` on ``m`` RBs at the
    target reliability, per agent. Returns ``(m, feasible)``; where infeasible ``m = max_rbs``."""
    g = np.asarray(snr_linear, dtype=np.float64)
    k = np.asarray(bits, dtype=np.float64)
    m = np.arange(1, int(max_rbs) + 1, dtype=np.float64)
    n = m * float(n_per_rb)  # (M,)
    idx = select_mcs(g[..., None], n, target_reliability, log_term)  # (..., M)
    fits = mcs_rate(idx) * n >= k[..., None]
    feasible = fits.any(axis=-1)
    first = np.argmax(fits, axis=-1) + 1
    return np.where(feasible, first, int(max_rbs)).astype(np.int64), feasible
