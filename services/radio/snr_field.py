"""The radio map: large-scale per-cell SNR over the grid, built once per run.

``SnrField(grid, config, seed)`` fixes, for the run:

- the AP cell (``config.ap`` or the map centre, see :class:`RadioConfig`);
- LoS / NLoS of every cell (:mod:`services.radio.los`);
- the Tx-Rx distance ``d = cell_size * ||cell - ap||`` (cell centres, clipped at ``d_min_m``)
  and the preset's path loss;
- static log-normal shadowing (one draw per run from ``seed``): two independent unit Gaussian
  fields, one for LoS and one for NLoS cells, each spatially correlated by a Gaussian filter
  whose autocorrelation falls to 1/e at the preset's correlation distance, scaled by the
  state's sigma. Shadowing is reciprocal: UL and DL share it.

``snr_ul_db`` / ``snr_dl_db`` are flat ``(H*W,)`` arrays indexed by flat cell, so the hot path
is a gather. Per-step small-scale fading is *not* stored: :meth:`instantaneous` applies a
Rayleigh power gain ``|h|^2 ~ Exp(1)`` drawn by the caller from its own seeded generator.
"""
from __future__ import annotations

import numpy as np
from scipy.ndimage import gaussian_filter

from services.mapf import rng as streams
from services.mapf.grid import Grid

from .config import RadioConfig
from .fbl import db_to_linear
from .los import los_map
from .pathloss import noise_dbm

_TRUNCATE = 4.0


def correlated_normal(shape: tuple[int, int], corr_cells: float, rng: np.random.Generator) -> np.ndarray:
    """A stationary unit-variance Gaussian field with autocorrelation ``exp(-d^2 / corr^2)``
    (``d`` in cells): white noise on a padded grid, Gaussian-filtered, cropped, renormalized by the
    kernel's energy so every cell has variance exactly 1."""
    h, w = shape
    sk = corr_cells / 2.0  # filtered white noise has autocorrelation exp(-d^2 / (4 sk^2))
    if sk < 0.5:
        return rng.standard_normal(shape)
    rad = int(_TRUNCATE * sk + 0.5)
    x = np.arange(-rad, rad + 1, dtype=np.float64)
    k = np.exp(-0.5 * (x / sk) ** 2)
    k /= k.sum()
    gain = float((k * k).sum())  # per axis
    z = rng.standard_normal((h + 2 * rad, w + 2 * rad))
    f = gaussian_filter(z, sk, truncate=_TRUNCATE, mode="constant")
    return f[rad:rad + h, rad:rad + w] / gain


class SnrField:
    """Large-scale SNR of every cell for one run (see module doc)."""

    def __init__(self, grid: Grid, config: RadioConfig | None = None, seed: int = 0):
        cfg = (config or RadioConfig()).validate()
        self.config = cfg
        self.grid = grid
        obs = grid.obstacles
        h, w = obs.shape
        self.ap = cfg.resolve_ap(obs)
        self.ap_cell = grid.cell(*self.ap)
        self.los = los_map(obs, self.ap)
        rr, cc = np.mgrid[0:h, 0:w]
        self.distance_m = cfg.cell_size_m * np.hypot(rr - self.ap[0], cc - self.ap[1])
        model = cfg.model
        self.path_loss_db = model.loss_db(self.distance_m, cfg.f0_ghz, self.los, cfg.d_min_m)
        if cfg.shadowing:
            rng = np.random.default_rng([int(seed) & 0xFFFFFFFFFFFF, streams.SHADOWING])
            z_los = correlated_normal((h, w), model.corr_los_m / cfg.cell_size_m, rng)
            z_nlos = correlated_normal((h, w), model.corr_nlos_m / cfg.cell_size_m, rng)
            self.shadowing_db = np.where(self.los, model.sigma_los_db * z_los, model.sigma_nlos_db * z_nlos)
        else:
            self.shadowing_db = np.zeros((h, w))
        self.noise_dbm = noise_dbm(cfg.b_rb_hz, cfg.nf_db)
        large = self.path_loss_db + self.shadowing_db
        self.snr_ul_db = (cfg.p_tx_ul_dbm - large - self.noise_dbm).ravel()
        self.snr_dl_db = (cfg.p_tx_dl_dbm - large - self.noise_dbm).ravel()
        self.snr_ul = db_to_linear(self.snr_ul_db)
        self.snr_dl = db_to_linear(self.snr_dl_db)
        for a in (self.snr_ul_db, self.snr_dl_db, self.snr_ul, self.snr_dl, self.los, self.distance_m,
                  self.path_loss_db, self.shadowing_db):
            a.setflags(write=False)

    @property
    def shape(self) -> tuple[int, int]:
        return self.grid.obstacles.shape

    def mean_linear(self, cells, direction: str = "ul") -> np.ndarray:
        return (self.snr_ul if direction == "ul" else self.snr_dl)[np.asarray(cells, dtype=np.int64)]

    def instantaneous(self, cells, gains=None, direction: str = "ul") -> np.ndarray:
        """Linear instantaneous SNR at ``cells``: the large-scale SNR times the fading power gains
        (``None`` or ``config.fading`` False: no fading)."""
        base = self.mean_linear(cells, direction)
        if gains is None or not self.config.fading:
            return base.copy()
        return base * np.asarray(gains, dtype=np.float64)

    def sample(self, cells, rng: np.random.Generator, direction: str = "ul") -> np.ndarray:
        """Linear instantaneous SNR with fresh Rayleigh fading: draws exactly ``len(cells)``
        standard exponentials from ``rng`` (also when fading is off, so streams stay aligned)."""
        cells = np.asarray(cells, dtype=np.int64)
        gains = rng.standard_exponential(cells.shape[0])
        return self.instantaneous(cells, gains, direction)
