"""The statistics every experiment reports: a mean with its 95 % Student-t interval, the one
paired-difference rule (per-seed differences, same seeds on both sides) and the one rule by which
a paired claim holds."""
from __future__ import annotations

import math

import numpy as np


def mean_ci95(x) -> tuple[float, float]:
    """Mean and half-width of the 95 % Student-t confidence interval."""
    x = np.asarray(x, np.float64)
    if len(x) < 2:
        return float(x.mean()) if len(x) else float("nan"), float("nan")
    from scipy import stats

    h = stats.t.ppf(0.975, len(x) - 1) * x.std(ddof=1) / math.sqrt(len(x))
    return float(x.mean()), float(h)


def paired_diff(a, b) -> dict:
    """Per-seed difference a - b: mean with its 95 % t-interval and the seeds won, tied, lost."""
    d = np.asarray(a, float) - np.asarray(b, float)
    m, h = mean_ci95(d)
    return {"mean": m, "ci95": h, "won": int((d > 0).sum()), "tied": int((d == 0).sum()),
            "lost": int((d < 0).sum()), "seeds": len(d)}


def paired_by_seed(a: dict, b: dict) -> dict | None:
    """:func:`paired_diff` of two ``{seed: value}`` maps over their common seeds (None below 2)."""
    seeds = sorted(set(a) & set(b))
    if len(seeds) < 2:
        return None
    return paired_diff([a[s] for s in seeds], [b[s] for s in seeds])


def holds(p: dict, strict: bool = False) -> bool:
    """A paired claim "a ≥ b" holds when the mean difference is ≥ 0, or its interval reaches 0
    (not distinguishable from equal); "a > b" (``strict``) needs the whole interval above 0."""
    if strict:
        return p["mean"] - p["ci95"] > 0
    return p["mean"] >= 0 or p["mean"] + p["ci95"] >= 0


def bootstrap_ci(values, resamples: int = 1000, seed: int = 0) -> tuple[float, float, float]:
    """Mean and the 2.5 / 97.5 percentiles of the mean over ``resamples`` bootstrap resamples."""
    v = np.asarray(values, np.float64)
    rng = np.random.default_rng(seed)
    means = v[rng.integers(0, len(v), (resamples, len(v)))].mean(axis=1)
    lo, hi = np.percentile(means, [2.5, 97.5])
    return float(v.mean()), float(lo), float(hi)
