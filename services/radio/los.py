"""Line of sight from the access point to every cell.

A cell is in LoS when the straight segment between the centre of the AP cell and the centre
of that cell passes through the interior of no obstacle cell. Both end cells are excluded
(the AP cell is free; an obstacle target is judged by the cells before it). A segment that
only touches a cell at a corner (it passes exactly through a lattice point) does not cross
it: squeezing diagonally between two obstacles keeps LoS.

The traversal is an exact integer grid walk (Amanatides-Woo with rational crossing times;
both endpoints are cell centres, so comparing crossing times is an integer comparison),
compiled with numba. All cells of a 81x65 map take a few milliseconds.
"""
from __future__ import annotations

import numba as nb
import numpy as np


@nb.njit(cache=True, nogil=True)
def _segment_clear(obs: np.ndarray, r0: int, c0: int, r1: int, c1: int) -> bool:
    dr = r1 - r0
    dc = c1 - c0
    adr = abs(dr)
    adc = abs(dc)
    sr = 1 if dr > 0 else -1
    sc = 1 if dc > 0 else -1
    r = r0
    c = c0
    k = 0
    j = 0
    while k < adr or j < adc:
        if k < adr and j < adc:
            # next row boundary at s = (2k+1) / (2 adr), next column boundary at (2j+1) / (2 adc)
            a = (2 * k + 1) * adc
            b = (2 * j + 1) * adr
            if a < b:
                r += sr
                k += 1
            elif b < a:
                c += sc
                j += 1
            else:  # through a lattice corner: go diagonally, touching the side cells only at a point
                r += sr
                c += sc
                k += 1
                j += 1
        elif k < adr:
            r += sr
            k += 1
        else:
            c += sc
            j += 1
        if r == r1 and c == c1:
            return True
        if obs[r, c]:
            return False
    return True


@nb.njit(cache=True, nogil=True)
def _los_all(obs: np.ndarray, ra: int, ca: int, out: np.ndarray) -> None:
    h, w = obs.shape
    for r in range(h):
        for c in range(w):
            out[r, c] = _segment_clear(obs, ra, ca, r, c)


def los_map(obstacles: np.ndarray, ap: tuple[int, int]) -> np.ndarray:
    """(H, W) bool: True where the cell is in line of sight of the AP cell ``ap = (row, col)``."""
    obs = np.ascontiguousarray(obstacles, dtype=np.bool_)
    out = np.empty(obs.shape, dtype=np.bool_)
    _los_all(obs, int(ap[0]), int(ap[1]), out)
    return out


def segment_clear(obstacles: np.ndarray, a: tuple[int, int], b: tuple[int, int]) -> bool:
    """True if the segment between the centres of cells ``a`` and ``b`` crosses no obstacle cell."""
    obs = np.ascontiguousarray(obstacles, dtype=np.bool_)
    return bool(_segment_clear(obs, int(a[0]), int(a[1]), int(b[0]), int(b[1])))
