"""Finite-blocklength loss and the MCS table."""
from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.radio.fbl import (FblError, capacity, db_to_linear, dispersion, fbl_loss, fbl_success,
                                mean_success_rayleigh)
from services.radio.mcs import EFFICIENCY, mcs_rate, rbs_needed, select_mcs

LOG2E = 1 / math.log(2)


def q_ref(x: float) -> float:
    return 0.5 * math.erfc(x / math.sqrt(2))


def loss_ref(g: float, k: float, n: float, log_term: bool = False) -> float:
    c = math.log2(1 + g)
    v = (1 - (1 + g) ** -2) * LOG2E ** 2
    extra = math.log2(n) / (2 * n) if log_term else 0.0
    return q_ref((c - k / n + extra) / math.sqrt(v / n))


# ---------------------------------------------------------------- reference values


def test_capacity_dispersion_reference():
    assert float(capacity(1.0)) == pytest.approx(1.0)
    assert float(capacity(3.0)) == pytest.approx(2.0)
    assert float(dispersion(1.0)) == pytest.approx(0.75 * LOG2E ** 2)
    assert float(dispersion(np.inf)) == pytest.approx(LOG2E ** 2)
    # small-SNR accuracy: V ~ 2 gamma (log2 e)^2
    assert float(dispersion(1e-12)) == pytest.approx(2e-12 * LOG2E ** 2, rel=1e-6)


def test_loss_reference_points():
    # gamma = 0 dB, n = 100, k = 50: z = 0.5 / sqrt(0.75 (log2 e)^2 / 100) = 4.0022, Q = 3.14e-5
    assert float(fbl_loss(1.0, 50, 100)) == pytest.approx(loss_ref(1.0, 50, 100), rel=1e-9)
    assert float(fbl_loss(1.0, 50, 100)) == pytest.approx(3.14e-5, rel=0.01)
    # R = C gives exactly 1/2
    assert float(fbl_loss(3.0, 2000, 1000)) == pytest.approx(0.5, abs=1e-12)
    # the normal approximation's max coding rate at n = 500, eps = 1e-3, 0 dB (Polyanskiy et al.):
    # R* = C - sqrt(V/n) Q^-1(eps) [+ log2(n)/(2n)]; sending k = n R* bits loses with probability eps
    qinv = 3.090232306167813
    for lt in (False, True):
        r = 1.0 - math.sqrt(0.75 * LOG2E ** 2 / 500) * qinv + (math.log2(500) / 1000 if lt else 0.0)
        assert float(fbl_loss(1.0, r * 500, 500, log_term=lt)) == pytest.approx(1e-3, rel=1e-6)
    # a typical default-radio point: 3472 bit on one RB (1080 uses) at 15 dB
    assert float(fbl_loss(db_to_linear(15.0), 3472, 1080)) == pytest.approx(
        loss_ref(10 ** 1.5, 3472, 1080), rel=1e-9)


def test_log_term_lowers_loss():
    assert float(fbl_loss(1.0, 80, 100, log_term=True)) < float(fbl_loss(1.0, 80, 100))
    assert float(fbl_loss(1.0, 80, 100, log_term=True)) == pytest.approx(loss_ref(1.0, 80, 100, True), rel=1e-9)


# ---------------------------------------------------------------- properties

snr_db_st = st.floats(-30, 60)
bits_st = st.integers(1, 50_000)
rbs_st = st.integers(1, 16)


@settings(max_examples=200, deadline=None)
@given(s=snr_db_st, k=bits_st, m=rbs_st, dk=st.integers(1, 5000), ds=st.floats(0.01, 20), dm=st.integers(1, 8))
def test_monotone(s, k, m, dk, ds, dm):
    n = 1080
    g = float(db_to_linear(s))
    p = float(fbl_loss(g, k, m * n))
    assert float(fbl_loss(g, k + dk, m * n)) >= p  # rises with bits
    assert float(fbl_loss(float(db_to_linear(s + ds)), k, m * n)) <= p  # falls with SNR
    assert float(fbl_loss(g, k, (m + dm) * n)) <= p  # falls with RBs


def test_monotone_vectorized_grid():
    s = np.linspace(-20, 50, 141)[:, None]
    k = np.array([100, 1256, 3472, 10_000])[None, :]
    p = fbl_loss(db_to_linear(s), k, 1080)
    assert np.all(np.diff(p, axis=0) <= 1e-15)
    assert np.all(np.diff(p, axis=1) >= -1e-15)


def test_limits():
    g = 1.0
    # n C - k grows: loss -> 0
    losses = [float(fbl_loss(g, 100, n)) for n in (120, 200, 400, 1000, 10_000)]
    assert all(a >= b for a, b in zip(losses, losses[1:])) and losses[-1] < 1e-12
    # R >> C: loss -> 1
    assert float(fbl_loss(g, 10_000, 100)) == pytest.approx(1.0)
    assert float(fbl_loss(db_to_linear(60), 1e6, 1080)) == pytest.approx(1.0)
    # edge cases by definition
    assert float(fbl_loss(g, 0, 100)) == 0.0
    assert float(fbl_loss(g, 10, 0)) == 1.0
    assert float(fbl_loss(0.0, 10, 100)) == 1.0


def test_numerically_safe_extremes():
    g = np.array([0.0, 1e-300, 1e-30, 1e-6, 1.0, 1e6, 1e30, 1e300, np.inf, -1.0])[:, None, None]
    k = np.array([0, 1, 1000, 1e9, 1e15])[None, :, None]
    n = np.array([0, 1, 1080, 1e9, 1e15])[None, None, :]
    with np.errstate(all="raise"):
        for lt in (False, True):
            p = fbl_loss(g, k, n, log_term=lt)
            assert p.shape == (10, 5, 5)
            assert np.all(np.isfinite(p)) and np.all((p >= 0) & (p <= 1))
        # dB far outside any link budget saturates without raising or NaN: 0 and +inf, which the
        # loss maps to certain failure and certain success
        lin = db_to_linear(np.array([-1e4, 1e4]))
        assert lin[0] == 0.0 and lin[1] == np.inf
        for lt in (False, True):
            assert fbl_loss(lin, 1000, 1080, log_term=lt).tolist() == [1.0, 0.0]
        p = mean_success_rayleigh(g[:, 0, 0], 1000, 1080)
        assert np.all((p >= 0) & (p <= 1))


def test_bad_input():
    with pytest.raises(FblError, match="^bits:"):
        fbl_loss(1.0, -1, 100)
    with pytest.raises(FblError, match="^n_total:"):
        fbl_loss(1.0, 10, -5)
    assert issubclass(FblError, ValueError)


def test_rayleigh_average_matches_monte_carlo():
    rng = np.random.default_rng(0)
    x = rng.standard_exponential(400_000)
    for s, k in ((20.0, 3472), (5.0, 1256), (30.0, 7888)):
        g = float(db_to_linear(s))
        mc = float(fbl_success(g * x, k, 1080).mean())
        assert float(mean_success_rayleigh(g, k, 1080)) == pytest.approx(mc, abs=3e-3)


# ---------------------------------------------------------------- MCS


def test_mcs_table_sorted_and_selection_meets_target():
    assert np.all(np.diff(EFFICIENCY) > 0)
    s = np.linspace(-10, 40, 51)
    g = db_to_linear(s)
    idx = select_mcs(g, 1080, 0.99)
    assert np.all(np.diff(idx) >= 0)  # better SNR, higher MCS
    ok = idx >= 0
    assert np.all(fbl_loss(g[ok], mcs_rate(idx[ok]) * 1080, 1080) <= 0.01 + 1e-12)
    nxt = np.minimum(idx + 1, EFFICIENCY.size - 1)
    top = (idx < EFFICIENCY.size - 1)
    assert np.all(fbl_loss(g[top], EFFICIENCY[nxt[top]] * 1080, 1080) > 0.01)
    assert idx[0] == -1 and idx[-1] == EFFICIENCY.size - 1


def test_rbs_needed():
    g = db_to_linear(np.array([30.0, 15.0, 5.0, -20.0]))
    m, ok = rbs_needed(g, np.full(4, 3472), 1080, 0.99, 8)
    assert list(ok) == [True, True, True, False]
    assert m[0] == 1 and m[0] <= m[1] <= m[2]
    for i in range(3):
        assert float(fbl_loss(g[i], 3472, m[i] * 1080)) <= 0.01
