"""The records behind ``cdc radio``: one packet's link budget at one distance, and the radio map
(per-cell SNR and p_success over a map, and its figure)."""
from __future__ import annotations

import math

import numpy as np

from services.radio.config import RadioConfig, RadioConfigError
from services.radio.fbl import capacity, db_to_linear, dispersion, fbl_loss, mean_success_rayleigh
from services.radio.mcs import mcs_rate, rbs_needed, select_mcs
from services.radio.messages import dl_bits, ul_bits
from services.radio.pathloss import noise_dbm


def packet_bits(cfg: RadioConfig, direction: str, bits: int | None, peers: int) -> int:
    """``bits`` when given, else the real UL / DL message size with ``peers`` FOV peers."""
    if peers < 0:
        raise RadioConfigError(f"--peers: must be >= 0, got {peers}")
    if bits is not None:
        if bits < 0:
            raise RadioConfigError(f"--bits: must be >= 0, got {bits}")
        return int(bits)
    if direction == "ul":
        return ul_bits(peers, cfg.hidden_dim)
    return dl_bits(peers, cfg.dl_payload)


def check_rbs(rbs: int) -> int:
    if rbs < 0:
        raise RadioConfigError(f"--rbs: RB count must be >= 0, got {rbs}")
    return int(rbs)


def link_budget(distance_m: float, nlos: bool, bits: int, rbs: int, cfg: RadioConfig, direction: str = "ul") -> dict:
    """The ``cdc radio link`` record (large-scale SNR: no shadowing, no fading)."""
    if not (isinstance(distance_m, (int, float)) and math.isfinite(distance_m) and distance_m > 0):
        raise RadioConfigError(f"--distance: must be a positive number of metres, got {distance_m!r}")
    los = not nlos
    pl = float(cfg.model.loss_db(distance_m, cfg.f0_ghz, los, cfg.d_min_m))
    p_tx = cfg.p_tx_ul_dbm if direction == "ul" else cfg.p_tx_dl_dbm
    noise = noise_dbm(cfg.b_rb_hz, cfg.nf_db)
    snr_db = p_tx - pl - noise
    g = float(db_to_linear(snr_db))
    n_rb = cfg.rb_channel_uses
    n = int(rbs) * n_rb
    p_loss = float(fbl_loss(g, bits, n, cfg.log_term))
    mcs = int(select_mcs(g, n, cfg.target_reliability, cfg.log_term)) if n > 0 else -1
    need, ok = rbs_needed(g, bits, n_rb, cfg.target_reliability, 64, cfg.log_term)
    return {
        "distance_m": float(distance_m),
        "los": los,
        "preset": cfg.model.name,
        "f0_ghz": cfg.f0_ghz,
        "direction": direction,
        "path_loss_db": round(pl, 4),
        "p_tx_dbm": p_tx,
        "noise_dbm": round(noise, 4),
        "snr_db": round(snr_db, 4),
        "capacity": float(capacity(g)),
        "dispersion": float(dispersion(g)),
        "rbs": int(rbs),
        "channel_uses_per_rb": n_rb,
        "channel_uses": n,
        "bits": int(bits),
        "rate": (bits / n) if n > 0 else None,
        "log_term": cfg.log_term,
        "p_loss": p_loss,
        "p_success": 1.0 - p_loss,
        "p_success_rayleigh": float(mean_success_rayleigh(g, bits, n, cfg.log_term)),
        "mcs_index": mcs if mcs >= 0 else None,
        "mcs_efficiency": float(mcs_rate(mcs)) if mcs >= 0 else None,
        "target_reliability": cfg.target_reliability,
        "rbs_needed": int(need) if bool(ok) else None,
    }


def parse_ap(s: str | None):
    if s is None:
        return None
    try:
        r, c = s.split(",")
        return int(r), int(c)
    except ValueError:
        raise RadioConfigError(f"--ap: expected ROW,COL, got {s!r}") from None


def radio_map_record(grid, field, bits: int, rbs: int, direction: str = "ul") -> dict:
    """Per-free-cell large-scale SNR and p_success (fading-averaged when fading is on)."""
    cfg = field.config
    free = grid.free_cells
    snr = field.snr_ul_db if direction == "ul" else field.snr_dl_db
    lin = db_to_linear(snr[free])
    n = rbs * cfg.rb_channel_uses
    if cfg.fading:
        p = mean_success_rayleigh(lin, bits, n, cfg.log_term)
    else:
        p = 1.0 - fbl_loss(lin, bits, n, cfg.log_term)
    rc = grid.rc(free)
    los = field.los.ravel()[free]

    def q(a):
        return {k: round(float(v), 4) for k, v in zip(("min", "p10", "median", "p90", "max"),
                                                      np.quantile(a, [0, 0.1, 0.5, 0.9, 1.0]))} if a.size else {}

    hist_edges = np.linspace(0, 1, 11)
    hist = np.histogram(p, bins=hist_edges)[0].tolist() if p.size else [0] * 10
    return {
        "map": grid.name,
        "shape": [grid.height, grid.width],
        "ap": [int(field.ap[0]), int(field.ap[1])],
        "direction": direction,
        "bits": int(bits),
        "rbs": int(rbs),
        "p_success_model": "rayleigh-average" if cfg.fading else "no-fading",
        "config": cfg.to_dict(),
        "summary": {
            "free_cells": int(free.size),
            "los_fraction": round(float(los.mean()), 4) if free.size else 0.0,
            "snr_db": q(snr[free]),
            "p_success": {**q(p), "mean": round(float(p.mean()), 4) if p.size else 0.0,
                          "frac_ge_0.95": round(float((p >= 0.95).mean()), 4) if p.size else 0.0,
                          "frac_lt_0.5": round(float((p < 0.5).mean()), 4) if p.size else 0.0,
                          "histogram_0.1": hist},
        },
        "cells": [{"row": int(r), "col": int(c), "los": bool(l), "snr_db": round(float(s), 3),
                   "p_success": round(float(v), 5)} for (r, c), l, s, v in zip(rc, los, snr[free], p)],
    }


def draw_radio_map(grid, field, rec: dict, out: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h, w = grid.height, grid.width
    direction = rec["direction"]
    snr = (field.snr_ul_db if direction == "ul" else field.snr_dl_db).reshape(h, w)
    obs = grid.obstacles
    psucc = np.full(h * w, np.nan)
    for cell in rec["cells"]:
        psucc[cell["row"] * w + cell["col"]] = cell["p_success"]
    fig, axes = plt.subplots(1, 2, figsize=(11, 5 * max(0.6, h / max(w, 1))), constrained_layout=True)
    panels = [(np.ma.masked_where(obs, snr), "viridis", f"{direction.upper()} SNR per RB [dB]", None),
              (np.ma.masked_where(obs, psucc.reshape(h, w)), "RdYlGn",
               f"p_success ({rec['bits']} bit on {rec['rbs']} RB, {rec['p_success_model']})", (0, 1))]
    for ax, (data, cmap, label, lim) in zip(axes, panels):
        cm = plt.get_cmap(cmap).with_extremes(bad="#303030")
        im = ax.imshow(data, cmap=cm, origin="upper", interpolation="nearest",
                       vmin=None if lim is None else lim[0], vmax=None if lim is None else lim[1])
        ax.plot(field.ap[1], field.ap[0], marker="*", color="white", markeredgecolor="black", markersize=16,
                linestyle="none", label="AP")
        ax.contour(field.los.astype(float), levels=[0.5], colors="white", linewidths=0.6, alpha=0.7)
        ax.set_xticks([])
        ax.set_yticks([])
        ax.set_title(label, fontsize=10)
        fig.colorbar(im, ax=ax, shrink=0.85)
    axes[0].legend(loc="upper right", fontsize=8)
    fig.suptitle(f"Radio map: {grid.name} (AP {tuple(field.ap)}, {field.config.model.name}, "
                 f"{field.config.f0_ghz:g} GHz; white line: LoS boundary)", fontsize=10)
    fig.savefig(out, dpi=130)
    plt.close(fig)
