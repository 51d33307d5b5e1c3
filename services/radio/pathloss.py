"""Large-scale path loss ``L = D log10(d) + B + F log10(f0)`` (d in m, f0 in GHz) and noise.

Presets follow 3GPP TR 38.901 Table 7.4.1-1:

- ``inh-office`` (indoor hotspot, office; the default):
  LoS  ``PL = 17.3 log10 d + 32.4 + 20 log10 f0``, shadowing sigma 3 dB;
  NLoS ``PL = max(PL_LoS, 38.3 log10 d + 17.3 + 24.9 log10 f0)``, sigma 8.03 dB.
- ``umi-street-canyon`` (urban micro):
  LoS  ``PL = 21 log10 d + 32.4 + 20 log10 f0``, sigma 4 dB;
  NLoS ``PL = max(PL_LoS, 35.3 log10 d + 22.4 + 21.3 log10 f0)``, sigma 7.82 dB.

Simplifications (documented in docs/radio.md): ``d`` is the 2-D Tx-Rx distance (the paper's
``||x - x_AP||``) clipped below at ``d_min_m`` (1 m, where the InH model starts); the UMi
breakpoint distance (about 200 m at 3.5 GHz) and its antenna-height terms are omitted, so
UMi LoS is the single-slope ``PL1``. Shadowing correlation distances (LoS / NLoS) come from
the same table: InH 10 m / 6 m, UMi 10 m / 13 m.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

THERMAL_NOISE_DBM_HZ = -174.0


@dataclass(frozen=True)
class PathLossModel:
    name: str
    los: tuple[float, float, float]  # (D, B, F)
    nlos: tuple[float, float, float]
    sigma_los_db: float
    sigma_nlos_db: float
    corr_los_m: float
    corr_nlos_m: float
    nlos_floor_los: bool = True  # NLoS loss is max(LoS, NLoS')

    def loss_db(self, distance_m, f0_ghz: float, los, d_min_m: float = 1.0) -> np.ndarray:
        """Path loss in dB, vectorized over ``distance_m`` and ``los`` (bool, broadcast)."""
        d = np.maximum(np.asarray(distance_m, dtype=np.float64), d_min_m)
        lf = np.log10(f0_ghz)
        ld = np.log10(d)
        pl_los = self.los[0] * ld + self.los[1] + self.los[2] * lf
        pl_n = self.nlos[0] * ld + self.nlos[1] + self.nlos[2] * lf
        if self.nlos_floor_los:
            pl_n = np.maximum(pl_los, pl_n)
        return np.where(np.asarray(los, dtype=bool), pl_los, pl_n)


PRESETS: dict[str, PathLossModel] = {
    "inh-office": PathLossModel("inh-office", (17.3, 32.4, 20.0), (38.3, 17.3, 24.9), 3.0, 8.03, 10.0, 6.0),
    "umi-street-canyon": PathLossModel("umi-street-canyon", (21.0, 32.4, 20.0), (35.3, 22.4, 21.3), 4.0, 7.82,
                                       10.0, 13.0),
}
PRESET_ALIASES = {"inh": "inh-office", "umi": "umi-street-canyon"}


def get_preset(name: str) -> PathLossModel:
    key = PRESET_ALIASES.get(name, name)
    if key not in PRESETS:
        raise KeyError(name)
    return PRESETS[key]


def noise_dbm(b_rb_hz: float, nf_db: float) -> float:
    """Noise power on one RB: ``-174 dBm/Hz + 10 log10(B_RB) + NF``."""
    return THERMAL_NOISE_DBM_HZ + 10.0 * float(np.log10(b_rb_hz)) + nf_db


def snr_db(p_tx_dbm: float, path_loss_db, b_rb_hz: float, nf_db: float) -> np.ndarray:
    """Large-scale per-RB SNR in dB: ``P_tx - L - P_noise``."""
    return p_tx_dbm - np.asarray(path_loss_db, dtype=np.float64) - noise_dbm(b_rb_hz, nf_db)
