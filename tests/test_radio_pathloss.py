"""Link budget: path loss presets, noise, LoS, the SNR field and radio-config validation."""
from __future__ import annotations

import math
from fractions import Fraction
from pathlib import Path

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from services.mapf.grid import Grid
from services.mapf.maps import resolve_map
from services.radio.config import RadioConfig, RadioConfigError
from services.radio.los import los_map, segment_clear
from services.radio.pathloss import PRESETS, noise_dbm, snr_db
from services.radio.snr_field import SnrField, correlated_normal

SHARED_MAPS = Path(__file__).resolve().parents[2] / "shared" / "maps"
INH = PRESETS["inh-office"]
UMI = PRESETS["umi-street-canyon"]


def shared_map(name: str) -> Grid:
    p = SHARED_MAPS / f"{name}.map"
    if not p.is_file():
        pytest.skip(f"benchmark map {p} not found (shared/maps must sit beside the repository)")
    return resolve_map(str(p))


# ---------------------------------------------------------------- reference values


def test_inh_los_reference_point():
    # 3GPP TR 38.901 InH LoS: 32.4 + 17.3 log10(10) + 20 log10(3.5) = 60.58 dB
    assert float(INH.loss_db(10.0, 3.5, True)) == pytest.approx(60.5814, abs=1e-3)
    assert float(INH.loss_db(10.0, 3.5, True)) == pytest.approx(60.6, abs=0.05)


def test_inh_nlos_reference_and_floor():
    # NLoS' = 38.3 log10 d + 17.3 + 24.9 log10 f0; at 10 m, 3.5 GHz: 69.147 dB
    assert float(INH.loss_db(10.0, 3.5, False)) == pytest.approx(38.3 + 17.3 + 24.9 * math.log10(3.5), abs=1e-9)
    # at 1 m NLoS' (30.85) is below LoS (43.28): the max with LoS applies
    assert float(INH.loss_db(1.0, 3.5, False)) == pytest.approx(float(INH.loss_db(1.0, 3.5, True)))
    assert INH.sigma_los_db == 3.0 and INH.sigma_nlos_db == 8.03


def test_umi_reference_point():
    # UMi-Street Canyon LoS PL1: 32.4 + 21 log10(100) + 20 log10(3.5) = 85.28 dB
    assert float(UMI.loss_db(100.0, 3.5, True)) == pytest.approx(32.4 + 42.0 + 20 * math.log10(3.5), abs=1e-9)
    nl = 35.3 * 2 + 22.4 + 21.3 * math.log10(3.5)
    assert float(UMI.loss_db(100.0, 3.5, False)) == pytest.approx(nl, abs=1e-9)


def test_noise_reference():
    # thermal noise in an LTE RB (180 kHz) is -121.45 dBm; with NF 9 dB: -112.45 dBm
    assert noise_dbm(180e3, 0.0) == pytest.approx(-121.447, abs=1e-3)
    assert noise_dbm(180e3, 9.0) == pytest.approx(-112.447, abs=1e-3)
    assert float(snr_db(23.0, 100.0, 180e3, 9.0)) == pytest.approx(23 - 100 + 112.447, abs=1e-3)


def test_distance_clipped_and_monotone():
    d = np.array([0.0, 0.5, 1.0, 2.0, 5.0, 50.0])
    pl = INH.loss_db(d, 3.5, True, d_min_m=1.0)
    assert pl[0] == pl[1] == pl[2]
    assert np.all(np.diff(pl[2:]) > 0)
    assert np.all(INH.loss_db(d, 3.5, False) >= pl)


# ---------------------------------------------------------------- line of sight


def _crosses_interior(p0, p1, r, c) -> bool:
    """Exact: does the segment p0-p1 pass through the open square [r, r+1] x [c, c+1]?"""
    lo, hi = Fraction(0), Fraction(1)
    for a0, a1, amin in ((p0[0], p1[0], r), (p0[1], p1[1], c)):
        da = a1 - a0
        if da == 0:
            if not (amin < a0 < amin + 1):
                return False
            continue
        t0, t1 = (amin - a0) / da, (amin + 1 - a0) / da
        if t0 > t1:
            t0, t1 = t1, t0
        lo, hi = max(lo, t0), min(hi, t1)
    return lo < hi


def _los_reference(obs: np.ndarray, ap) -> np.ndarray:
    h, w = obs.shape
    out = np.ones((h, w), bool)
    p0 = (Fraction(2 * ap[0] + 1, 2), Fraction(2 * ap[1] + 1, 2))
    for r1 in range(h):
        for c1 in range(w):
            p1 = (Fraction(2 * r1 + 1, 2), Fraction(2 * c1 + 1, 2))
            for r in range(min(ap[0], r1), max(ap[0], r1) + 1):
                for c in range(min(ap[1], c1), max(ap[1], c1) + 1):
                    if (r, c) in ((ap[0], ap[1]), (r1, c1)) or not obs[r, c]:
                        continue
                    if _crosses_interior(p0, p1, r, c):
                        out[r1, c1] = False
    return out


@settings(max_examples=25, deadline=None)
@given(seed=st.integers(0, 10_000), h=st.integers(2, 9), w=st.integers(2, 9), dens=st.floats(0.0, 0.5))
def test_los_matches_exact_geometry(seed, h, w, dens):
    rng = np.random.default_rng(seed)
    obs = rng.random((h, w)) < dens
    free = np.flatnonzero(~obs.ravel())
    assume(free.size > 0)
    a = free[rng.integers(free.size)]
    ap = (int(a // w), int(a % w))
    assert np.array_equal(los_map(obs, ap), _los_reference(obs, ap))


def test_los_wall_and_corner_rules():
    obs = np.zeros((5, 5), bool)
    obs[:, 2] = True
    obs[2, 2] = False  # a gap in the wall
    lm = los_map(obs, (2, 0))
    assert lm[2, 4] and not lm[0, 4] and not lm[4, 4]
    # squeezing diagonally between two obstacles through a lattice corner keeps LoS
    obs2 = np.zeros((2, 2), bool)
    obs2[0, 1] = obs2[1, 0] = True
    assert segment_clear(obs2, (0, 0), (1, 1))


# ---------------------------------------------------------------- SNR field


def test_field_defaults_and_determinism():
    g = resolve_map("gen:random:24x24:0.2:seed=3")
    a = SnrField(g, RadioConfig(), seed=7)
    b = SnrField(g, RadioConfig(), seed=7)
    c = SnrField(g, RadioConfig(), seed=8)
    assert np.array_equal(a.snr_ul_db, b.snr_ul_db)
    assert not np.array_equal(a.snr_ul_db, c.snr_ul_db)
    assert np.array_equal(a.los, c.los) and np.array_equal(a.path_loss_db, c.path_loss_db)
    assert not g.obstacles[a.ap]
    assert np.all(np.isfinite(a.snr_ul_db)) and np.all(np.isfinite(a.snr_dl_db))
    # DL = UL + (P_dl - P_ul): shadowing is reciprocal
    cfg = RadioConfig()
    assert np.allclose(a.snr_dl_db - a.snr_ul_db, cfg.p_tx_dl_dbm - cfg.p_tx_ul_dbm)
    nosh = SnrField(g, RadioConfig(shadowing=False), seed=7)
    assert np.all(nosh.shadowing_db == 0)


def test_ap_default_centre_or_nearest_free():
    obs = np.zeros((9, 9), bool)
    obs[4, 4] = True
    g = Grid(obs)
    assert RadioConfig().resolve_ap(obs) == (3, 4)  # nearest free, smallest flat index on ties
    assert RadioConfig().resolve_ap(np.zeros((8, 10), bool)) == (4, 5)
    assert SnrField(g, RadioConfig(ap=(0, 0))).ap == (0, 0)


@pytest.mark.parametrize("ap,msg", [((9, 0), "outside"), ((-1, 2), "outside"), ((4, 4), "obstacle")])
def test_ap_bad(ap, msg):
    obs = np.zeros((9, 9), bool)
    obs[4, 4] = True
    with pytest.raises(RadioConfigError, match=r"^ap: .*" + msg):
        SnrField(Grid(obs), RadioConfig(ap=ap))


def test_fading_sample_draws_fixed_count():
    g = resolve_map("gen:empty:8x8")
    f = SnrField(g, RadioConfig(fading=False))
    r1, r2 = np.random.default_rng(1), np.random.default_rng(1)
    s = f.sample(np.arange(5), r1)
    r2.standard_exponential(5)
    assert r1.bit_generator.state == r2.bit_generator.state
    assert np.allclose(s, f.mean_linear(np.arange(5)))  # fading off: the large-scale SNR


def test_correlated_shadowing_unit_variance():
    rng = np.random.default_rng(0)
    z = np.stack([correlated_normal((30, 30), 6.0, rng) for _ in range(60)])
    assert abs(z.std() - 1.0) < 0.08
    # neighbours are correlated, far cells are not
    near = np.corrcoef(z[:, 10, 10], z[:, 10, 11])[0, 1]
    assert near > 0.8


def test_den312d_field():
    """The field of a benchmark map (its build time, target <= 0.5 s, is `cdc bench radio`'s)."""
    g = shared_map("den312d")
    f = SnrField(g, RadioConfig(), 1)
    assert f.shape == (81, 65)


# ---------------------------------------------------------------- config validation


@pytest.mark.parametrize("kw,field", [
    (dict(b_rb_hz=0.0), "b_rb_hz"), (dict(b_rb_hz=-1e3), "b_rb_hz"), (dict(eta=0.0), "eta"),
    (dict(eta=1.5), "eta"), (dict(t_slot_s=0.0), "t_slot_s"), (dict(t_slot_s=1e-9), "t_slot_s"),
    (dict(c_ul=-1), "c_ul"), (dict(c_dl=-3), "c_dl"), (dict(f0_ghz=float("nan")), "f0_ghz"),
    (dict(cell_size_m=0), "cell_size_m"), (dict(preset="moon"), "preset"),
    (dict(target_reliability=1.0), "target_reliability"), (dict(hidden_dim=-1), "hidden_dim"),
    (dict(dl_payload="maps"), "dl_payload"), (dict(max_rbs_per_sender=0), "max_rbs_per_sender"),
    (dict(ap=(1.5, 2)), "ap"), (dict(nf_db=float("inf")), "nf_db"),
])
def test_config_bad_values(kw, field):
    with pytest.raises(RadioConfigError) as e:
        RadioConfig(**kw)
    msg = str(e.value)
    assert msg.startswith(field + ":") and "\n" not in msg
    assert isinstance(e.value, ValueError)


def test_config_eta_one_ok_and_roundtrip():
    cfg = RadioConfig(eta=1.0, ap=(2, 3))
    assert cfg.rb_channel_uses == int(1.44e6 * 1e-3)
    assert RadioConfig.from_dict(cfg.to_dict()) == cfg
    assert RadioConfig().rb_channel_uses == 1080
    with pytest.raises(RadioConfigError, match="^bogus:"):
        RadioConfig.from_dict({"bogus": 1})


@pytest.mark.parametrize("rch", [-0.1, 1.01, float("nan"), "0.5"])
def test_budgets_bad_rch(rch):
    with pytest.raises(RadioConfigError, match="^rch:"):
        RadioConfig().budgets(10, rch)


def test_budgets_default_k_o():
    assert RadioConfig().budgets(256, 0.25) == (64, 64, 64)
    assert RadioConfig(c_ul=10, c_dl=0).budgets(5, 1.0) == (5, 10, 0)
    assert RadioConfig().budgets(3, 0.5) == (2, 2, 2)  # round half to even: round(1.5) = 2
