"""The cloud's packet-error tables: per cell, the FBL loss of a UL or DL packet sent from there.

The cloud knows the radio *model* (the map's large-scale SNR field and the FBL formula), never the
next draw: a table row is the loss at each cell's large-scale SNR, averaged over Rayleigh fading
when the radio config fades. NumPy only (no torch): ``hybrid``'s context (the PER channel, p_DL)
and ``hybrid-plan``'s p_DL both read it.
"""
from __future__ import annotations

import numpy as np

from services.radio.fbl import fbl_loss, mean_success_rayleigh
from services.radio.messages import dl_bits, ul_bits
from services.radio.snr_field import SnrField


class PerMap:
    """Per-cell UL loss probability for each FOV peer count (the packet size it implies).

    ``table[p, cell]`` = loss of a UL with ``p`` peers (``ul_bits(p, hidden_dim)`` bits) on
    ``rbs`` RBs at the cell's large-scale UL SNR, averaged over Rayleigh fading when ``fading``
    (a 0.1 dB grid of SNR evaluated with ``mean_success_rayleigh``, interpolated per cell);
    1 on obstacles. Rows are filled on first use (:meth:`ensure`)."""

    def __init__(self, field: SnrField, hidden_dim: int, rbs: int = 1, fading: bool | None = None,
                 max_peers: int = 48, step_db: float = 0.1, link: str = "ul"):
        """``link = "dl"``: the same table for DL packets (``dl_bits`` of the radio's DL payload at
        the cell's large-scale DL SNR): ``1 - table`` is the cloud's predicted DL success p_DL."""
        cfg = field.config
        if link not in ("ul", "dl"):
            raise ValueError(f"link: 'ul' or 'dl', got {link!r}")
        self.link = link
        self.field, self.hidden_dim, self.rbs = field, int(hidden_dim), int(rbs)
        self.fading = bool(cfg.fading if fading is None else fading)
        self.n_total = self.rbs * cfg.rb_channel_uses
        self.log_term = bool(cfg.log_term)
        self.max_peers = int(max_peers)
        self._free = ~field.grid.obstacles.ravel()
        snr_db = np.asarray(field.snr_ul_db if link == "ul" else field.snr_dl_db, np.float64)
        self._snr_db_free = snr_db[self._free]
        lo, hi = (float(self._snr_db_free.min()), float(self._snr_db_free.max())) if self._free.any() else (0.0, 0.0)
        self._grid_db = np.arange(lo, hi + step_db, step_db) if hi > lo else np.array([lo, lo + step_db])
        self.table = np.ones((self.max_peers + 1, field.grid.size), np.float32)
        self._done = np.zeros(self.max_peers + 1, bool)

    def bits(self, peers: int) -> int:
        if self.link == "dl":
            return dl_bits(int(peers), self.field.config.dl_payload)
        return ul_bits(int(peers), self.hidden_dim)

    def _row(self, p: int) -> np.ndarray:
        b = self.bits(p)
        out = np.ones(self.field.grid.size, np.float32)
        if self.fading:
            curve = 1.0 - mean_success_rayleigh(np.power(10.0, self._grid_db / 10.0), b, self.n_total, self.log_term)
            out[self._free] = np.interp(self._snr_db_free, self._grid_db, curve)
        else:
            out[self._free] = fbl_loss(np.power(10.0, self._snr_db_free / 10.0), b, self.n_total, self.log_term)
        return out

    def ensure(self, peer_counts: np.ndarray) -> np.ndarray:
        """Fill the rows for ``peer_counts`` (clipped to ``max_peers``); returns the row indices."""
        p = np.minimum(np.asarray(peer_counts, np.int64), self.max_peers)
        for v in np.unique(p):
            if not self._done[v]:
                self.table[v] = self._row(int(v))
                self._done[v] = True
        return p

    def warm(self) -> None:
        self.ensure(np.arange(self.max_peers + 1))
