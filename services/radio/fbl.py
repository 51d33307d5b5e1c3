"""Finite-blocklength (FBL) packet loss: the normal approximation for quasi-static AWGN.

For a packet of ``k`` information bits sent over ``n`` complex channel uses at per-use SNR
``gamma`` (linear)::

    C(gamma) = log2(1 + gamma)                                  [bit / channel use]
    V(gamma) = (1 - (1 + gamma)^-2) (log2 e)^2                  [bit^2 / channel use]
    R        = k / n
    p_loss   = Q((C - R) / sqrt(V / n))                          (the paper's formula)
    p_loss   = Q((C - R + log2(n) / (2 n)) / sqrt(V / n))        (``log_term=True``)

``n`` is the *total* blocklength of the packet: ``m`` resource blocks of ``n_rb`` channel uses
each give ``n = m * n_rb``. Everything is vectorized (NumPy broadcasting) and numerically
safe: no NaN, no overflow warning, results always in ``[0, 1]``, at any SNR from 0 to inf.

Edge cases, by definition: ``bits == 0`` (nothing to send) is never lost; ``n == 0`` (no
channel uses granted) always is; ``gamma == 0`` loses every non-empty packet.
"""
from __future__ import annotations

import numpy as np
from scipy.special import ndtr

LOG2E = 1.0 / np.log(2.0)
LOG2E_SQ = LOG2E * LOG2E


class FblError(ValueError):
    """Bad input to the FBL model (negative bits or blocklength)."""


def capacity(snr_linear) -> np.ndarray:
    """Shannon capacity ``log2(1 + gamma)`` in bit per channel use (stable for tiny gamma)."""
    g = np.maximum(np.asarray(snr_linear, dtype=np.float64), 0.0)
    with np.errstate(all="ignore"):
        return np.log1p(g) * LOG2E


def dispersion(snr_linear) -> np.ndarray:
    """Channel dispersion ``(1 - (1 + gamma)^-2) (log2 e)^2``, written as
    ``gamma (2 + gamma) / (1 + gamma)^2`` scaled, so it is accurate for tiny gamma and finite at inf."""
    g = np.maximum(np.asarray(snr_linear, dtype=np.float64), 0.0)
    with np.errstate(all="ignore"):
        inv = 1.0 / (1.0 + g)  # in (0, 1]; 0 at inf
        v = (1.0 - inv * inv)
        # for small gamma, 1 - inv^2 loses digits; use the exact rational form there
        small = g < 1e-3
        if np.any(small):
            v = np.where(small, g * (2.0 + g) * inv * inv, v)
    return v * LOG2E_SQ


def fbl_loss(snr_linear, bits, n_total, log_term: bool = False) -> np.ndarray:
    """Packet loss probability (vectorized, broadcasting over all three inputs).

    ``snr_linear``: per-channel-use SNR (linear, >= 0; negative values are treated as 0);
    ``bits``: information bits of the packet (>= 0); ``n_total``: total channel uses (>= 0).
    Returns float64 in [0, 1].
    """
    g = np.maximum(np.asarray(snr_linear, dtype=np.float64), 0.0)
    k = np.asarray(bits, dtype=np.float64)
    n = np.asarray(n_total, dtype=np.float64)
    if np.any(k < 0) or np.any(np.isnan(k)):
        raise FblError("bits: must be >= 0")
    if np.any(n < 0) or np.any(np.isnan(n)):
        raise FblError("n_total: blocklength must be >= 0")
    c = capacity(g)
    with np.errstate(all="ignore"):
        v = dispersion(g)
        n_safe = np.where(n > 0, n, 1.0)
        rate = k / n_safe
        margin = c - rate
        if log_term:
            margin = margin + np.log2(np.maximum(n_safe, 1.0)) / (2.0 * n_safe)
        # z = margin / sqrt(V / n) = margin * sqrt(n / V); V == 0 only at gamma == 0
        scale = np.sqrt(n_safe / np.where(v > 0, v, 1.0))
        z = np.where(v > 0, margin * scale, np.where(margin > 0, np.inf, -np.inf))
        # inf * 0 (C = inf and R = inf never happens: R finite) -> guard NaN anyway
        z = np.where(np.isnan(z), -np.inf, z)
        p = ndtr(-z)
        p = np.where(n > 0, p, 1.0)
        p = np.where(k > 0, p, 0.0)
        return np.clip(p, 0.0, 1.0)


def fbl_success(snr_linear, bits, n_total, log_term: bool = False) -> np.ndarray:
    return 1.0 - fbl_loss(snr_linear, bits, n_total, log_term)


def db_to_linear(db) -> np.ndarray:
    with np.errstate(all="ignore"):
        return np.power(10.0, np.asarray(db, dtype=np.float64) / 10.0)


def linear_to_db(lin) -> np.ndarray:
    with np.errstate(all="ignore"):
        return 10.0 * np.log10(np.asarray(lin, dtype=np.float64))


# Quadrature for fading averages over |h|^2 ~ Exp(1): nodes uniform in y = ln|h|^2 on [-23, 3.5]
# (about 0.29 dB apart, so a FBL step is resolved; gains below 1e-10 are dropped: their mass
# is 1e-10), weights e^(y - e^y) dy normalized to sum 1.
def _exp_quadrature(j: int) -> tuple[np.ndarray, np.ndarray]:
    y = np.linspace(-23.0, 3.5, int(j))
    wts = np.exp(y - np.exp(y))
    return np.exp(y), wts / wts.sum()


def mean_success_rayleigh(mean_snr_linear, bits, n_total, log_term: bool = False, nodes: int = 400) -> np.ndarray:
    """``E_h[1 - p_loss(gamma |h|^2)]`` with ``|h|^2 ~ Exp(1)`` (Rayleigh block fading), by
    quadrature in ``ln |h|^2`` (accurate to about 1e-3 in probability). Broadcasts over the
    inputs; returns an array of their broadcast shape."""
    g = np.asarray(mean_snr_linear, dtype=np.float64)
    k = np.asarray(bits, dtype=np.float64)
    n = np.asarray(n_total, dtype=np.float64)
    shape = np.broadcast_shapes(g.shape, k.shape, n.shape)
    x, wts = _exp_quadrature(nodes)
    g, k, n = (np.broadcast_to(a, shape)[..., None] for a in (g, k, n))
    with np.errstate(all="ignore"):
        return fbl_success(g * x, k, n, log_term) @ wts
