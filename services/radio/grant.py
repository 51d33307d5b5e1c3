"""The DL grant rule, one copy for the channel (which enforces it) and the cloud (which scores).

Candidates are the eligible agents (their UL was delivered this step); they are ranked by ``key``
descending, ties by agent id ascending (a stable sort), NaN keys last; walking the ranking, an
agent is granted when fewer than ``c_dl`` are granted and its ``m_i`` RBs still fit ``rb_budget``;
one that does not fit is skipped and the walk goes on (a later, smaller DL may still fit). So
neither ``c_dl`` nor the RB budget is ever exceeded, and the result is a deterministic function
of the inputs. ``positive_only`` drops candidates whose key is not > 0.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass
class DlGrant:
    granted: np.ndarray  # (N,) bool
    rbs: np.ndarray  # (N,) int64: m_i where granted, else 0
    key: np.ndarray  # (N,) float64 ranking key (the score, or p_DL)
    order: np.ndarray  # candidate ids in rank order


def grant(key: np.ndarray, eligible: np.ndarray, rbs: np.ndarray, c_dl: int, rb_budget: int,
          positive_only: bool = False) -> DlGrant:
    """Rank eligible agents by ``key`` (desc, ties by id, NaN last), grant while ``< c_dl`` granted
    and the RBs fit ``rb_budget``, skipping what does not fit (module doc)."""
    key = np.asarray(key, np.float64)
    el = np.asarray(eligible, bool)
    m = np.asarray(rbs, np.int64)
    n = key.shape[0]
    if c_dl < 0 or rb_budget < 0:
        raise ValueError(f"c_dl, rb_budget: must be >= 0, got {c_dl} and {rb_budget}")
    cand = np.flatnonzero(el & (key > 0) if positive_only else el)
    k = np.where(np.isnan(key[cand]), -np.inf, key[cand])
    order = cand[np.argsort(-k, kind="stable")]  # cand is ascending: ties keep id order
    granted = np.zeros(n, bool)
    used = cnt = 0
    for i in order:
        if cnt >= c_dl:
            break
        if used + m[i] <= rb_budget:
            granted[i] = True
            used += int(m[i])
            cnt += 1
    return DlGrant(granted, np.where(granted, m, 0), key, order)
