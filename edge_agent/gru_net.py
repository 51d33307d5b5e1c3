"""The CNN-GRU local policy's forward pass in NumPy alone (the edge never imports torch).

It reads the ``.npz`` that ``services.learn.local_net.export_npz`` writes and computes exactly
what ``LocalNet.step`` computes (equal to 1e-5, tested), batched over the agents an edge hosts:

- convolutions as one gather (im2col with precomputed flat indices; a "sink" column of zeros
  stands in for the padding) and one matmul each, activations kept as (rows, channels);
- every matmul stacked per agent ((n, rows, k) @ (k, m): one product of the same shape for each
  agent), so an agent's logits and h_t are the same bits whatever batch it is computed in. One
  2-D GEMM over all agents' rows is not: BLAS picks its blocking and kernels by the batch shape
  and the CPU (measured with OpenBLAS here: batches of 1, 2, 3, 7, 31 or 33 agents gave rows
  differing from the same agents in a batch of 256 by up to 1e-6, under OPENBLAS_CORETYPE=Haswell
  every batch size did), and an edge process hosts a different batch than batch mode does, while
  the sampled actions and the int8 h_t on the UL must not depend on the split (tested in
  ``tests/test_local_gru.py``);
- the GRU with PyTorch's gate order (r, z, n) and bias placement (``b_hn`` inside the reset
  gate's product: ``n = tanh(W_in x + b_in + r * (W_hn h + b_hn))``).

A checkpoint that is missing, corrupt, of another format or of the wrong shape raises
:class:`CheckpointError` with one line naming the file and the field.
"""
from __future__ import annotations

import json
import zipfile
from pathlib import Path

import numpy as np

FORMAT = "cdc-local-gru/1"
N_ACTIONS = 5


class CheckpointError(ValueError):
    """A local-policy checkpoint that cannot be used (one line: file and field)."""


def _patch_index(h: int, w: int, c: int, k: int, pad: int, chw: bool) -> tuple[np.ndarray, int, int]:
    """Flat indices (out cells, c*k*k) of each output cell's receptive field, for an input laid out
    CHW (``chw``) or HWC, with out-of-map taps pointing at the sink index ``c*h*w``."""
    ho, wo = h + 2 * pad - k + 1, w + 2 * pad - k + 1
    sink = c * h * w
    idx = np.full((ho * wo, c * k * k), sink, np.int64)
    for oy in range(ho):
        for ox in range(wo):
            col = 0
            taps = [(ci, dy, dx) for ci in range(c) for dy in range(k) for dx in range(k)] if chw else \
                   [(ci, dy, dx) for dy in range(k) for dx in range(k) for ci in range(c)]
            for ci, dy, dx in taps:
                y, x = oy + dy - pad, ox + dx - pad
                if 0 <= y < h and 0 <= x < w:
                    idx[oy * wo + ox, col] = ci * h * w + y * w + x if chw else (y * w + x) * c + ci
                col += 1
    return idx, ho, wo


def _rows_matmul(x: np.ndarray, w: np.ndarray) -> np.ndarray:
    """``x @ w`` for rows ``x`` (n, k), one (1, k) @ (k, m) product per row (see the module doc)."""
    return np.matmul(np.asarray(x, np.float32)[:, None, :], w)[:, 0]


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 0.5 * (np.tanh(0.5 * x) + 1.0)  # no overflow for large |x|


class GruNet:
    """The exported network; :meth:`step` runs one control step for a batch of agents."""

    def __init__(self, path: str | Path):
        self.path = str(path)
        self.config, self.meta = self._load(Path(path))

    def _field(self, z, name: str, shape: tuple) -> np.ndarray:
        if name not in z.files:
            raise CheckpointError(f"{self.path}: field {name!r} missing")
        a = z[name]
        if a.shape != shape:
            raise CheckpointError(f"{self.path}: field {name!r} has shape {a.shape}, expected {shape}")
        if a.dtype != np.float32:
            raise CheckpointError(f"{self.path}: field {name!r} has dtype {a.dtype}, expected float32")
        if not np.isfinite(a).all():
            raise CheckpointError(f"{self.path}: field {name!r} holds non-finite values")
        return a

    def _load(self, p: Path) -> tuple[dict, dict]:
        if not p.is_file():
            raise CheckpointError(f"{p}: checkpoint file not found")
        try:
            z = np.load(p, allow_pickle=False)
            info = json.loads(str(z["__info__"]))
        except (OSError, ValueError, KeyError, zipfile.BadZipFile, EOFError) as e:
            raise CheckpointError(f"{p}: not a readable checkpoint (.npz with __info__): "
                                  f"{str(e).splitlines()[0] if str(e) else type(e).__name__}") from None
        with z:
            if not isinstance(info, dict) or info.get("format") != FORMAT:
                raise CheckpointError(f"{p}: field '__info__.format' is {info.get('format') if isinstance(info, dict) else info!r}, "
                                      f"expected {FORMAT!r}")
            cfg = info.get("config")
            keys = ("fov", "c1", "c2", "c3", "fc", "d_h", "recurrent")
            if not isinstance(cfg, dict) or any(k not in cfg for k in keys):
                raise CheckpointError(f"{p}: field '__info__.config' must hold {', '.join(keys)}")
            f, c1, c2, c3, fc, d_h = (int(cfg[k]) for k in keys[:6])
            # in_ch: the FOV's channels (3: obstacles, agents, guide; local-follow adds its plan);
            # checkpoints written before the field existed have 3
            in_ch = int(cfg.get("in_ch", 3))
            if f < 5 or min(c1, c2, c3, fc, d_h, in_ch) < 1:
                raise CheckpointError(f"{p}: field '__info__.config' has invalid sizes {cfg}")
            rec = bool(cfg["recurrent"])
            w1 = self._field(z, "conv1.weight", (c1, in_ch, 3, 3))
            b1 = self._field(z, "conv1.bias", (c1,))
            w2 = self._field(z, "conv2.weight", (c2, c1, 3, 3))
            b2 = self._field(z, "conv2.bias", (c2,))
            w3 = self._field(z, "conv3.weight", (c3, c2, 3, 3))
            b3 = self._field(z, "conv3.bias", (c3,))
            s3 = f - 4
            wf = self._field(z, "fc.weight", (fc, c3 * s3 * s3 + 4))
            bf = self._field(z, "fc.bias", (fc,))
            if rec:
                w_ih = self._field(z, "gru.weight_ih", (3 * d_h, fc))
                w_hh = self._field(z, "gru.weight_hh", (3 * d_h, d_h))
                b_ih = self._field(z, "gru.bias_ih", (3 * d_h,))
                b_hh = self._field(z, "gru.bias_hh", (3 * d_h,))
            else:
                w_ff = self._field(z, "ff.weight", (d_h, fc))
                b_ff = self._field(z, "ff.bias", (d_h,))
            wp = self._field(z, "pi.weight", (N_ACTIONS, d_h))
            bp = self._field(z, "pi.bias", (N_ACTIONS,))
            wv = self._field(z, "v.weight", (1, d_h))
            bv = self._field(z, "v.bias", (1,))
        self.fov, self.d_h, self.recurrent, self.in_ch = f, d_h, rec, in_ch
        # conv1 reads the CHW FOV (in_ch, f, f) with padding 1; later layers read (cells, channels) rows.
        self._i1, h1, _ = _patch_index(f, f, in_ch, 3, 1, chw=True)
        self._i2, h2, _ = _patch_index(h1, h1, c1, 3, 0, chw=False)
        self._i3, h3, _ = _patch_index(h2, h2, c2, 3, 0, chw=False)
        self._w1, self._b1 = np.ascontiguousarray(w1.reshape(c1, -1).T), b1
        self._w2, self._b2 = np.ascontiguousarray(w2.transpose(0, 2, 3, 1).reshape(c2, -1).T), b2
        self._w3, self._b3 = np.ascontiguousarray(w3.transpose(0, 2, 3, 1).reshape(c3, -1).T), b3
        self._c = (c1, c2, c3)
        self._cells = (h1 * h1, h2 * h2, h3 * h3)
        # torch flattens conv3's output as (channel, y, x); ours is (y, x, channel): permute fc's columns.
        conv_cols = wf[:, :c3 * h3 * h3].reshape(fc, c3, h3 * h3).transpose(0, 2, 1).reshape(fc, -1)
        self._wf_conv = np.ascontiguousarray(conv_cols.T)
        self._wf_vec = np.ascontiguousarray(wf[:, c3 * h3 * h3:].T)  # goal_vec (2) ++ coords (2)
        self._bf = bf
        if rec:
            self._w_ih, self._w_hh = np.ascontiguousarray(w_ih.T), np.ascontiguousarray(w_hh.T)
            self._b_ih, self._b_hh = b_ih, b_hh
        else:
            self._w_ff, self._b_ff = np.ascontiguousarray(w_ff.T), b_ff
        self._w_heads = np.ascontiguousarray(np.concatenate([wp, wv], 0).T)  # (d_h, 6)
        self._b_heads = np.concatenate([bp, bv])
        return {**{k: cfg[k] for k in keys}, "in_ch": in_ch}, info.get("meta", {})

    def zero_state(self, n: int) -> np.ndarray:
        return np.zeros((n, self.d_h), np.float32)

    def step(self, fov: np.ndarray, goal_vec: np.ndarray, coords: np.ndarray, h: np.ndarray):
        """(fov (n,C,F,F), goal_vec (n,2), coords (n,2), h (n,d_h)) -> (logits (n,5), value (n,), h_t).
        Logits are unmasked; masking happens at selection (``select_actions``)."""
        n = fov.shape[0]
        if fov.shape[1:] != (self.in_ch, self.fov, self.fov):
            raise ValueError(f"fov: the checkpoint {self.path} expects (n, {self.in_ch}, {self.fov}, {self.fov}), "
                             f"got {fov.shape}")
        c1, c2, c3 = self._c
        k1, k2, k3 = self._cells
        x = np.empty((n, self.in_ch * self.fov * self.fov + 1), np.float32)
        x[:, :-1] = fov.reshape(n, -1)
        x[:, -1] = 0.0
        a = np.matmul(x.take(self._i1, axis=1), self._w1)  # (n, k1, c1): one product per agent
        a += self._b1
        np.maximum(a, 0.0, out=a)
        a = a.reshape(n, k1 * c1)  # (n, cells*channels): HWC rows, the layout _i2 indexes
        a = np.matmul(a.take(self._i2, axis=1), self._w2)
        a += self._b2
        np.maximum(a, 0.0, out=a)
        a = a.reshape(n, k2 * c2)
        a = np.matmul(a.take(self._i3, axis=1), self._w3)
        a += self._b3
        np.maximum(a, 0.0, out=a)
        e = _rows_matmul(a.reshape(n, k3 * c3), self._wf_conv)
        e += _rows_matmul(goal_vec, self._wf_vec[:2]) + _rows_matmul(coords, self._wf_vec[2:]) + self._bf
        np.maximum(e, 0.0, out=e)
        if self.recurrent:
            gi = _rows_matmul(e, self._w_ih) + self._b_ih
            gh = _rows_matmul(h, self._w_hh) + self._b_hh
            d = self.d_h
            r = _sigmoid(gi[:, :d] + gh[:, :d])
            z = _sigmoid(gi[:, d:2 * d] + gh[:, d:2 * d])
            nn_ = np.tanh(gi[:, 2 * d:] + r * gh[:, 2 * d:])
            h_new = (nn_ + z * (h - nn_)).astype(np.float32, copy=False)  # (1 - z) n + z h
        else:
            h_new = np.tanh(_rows_matmul(e, self._w_ff) + self._b_ff).astype(np.float32, copy=False)
        out = _rows_matmul(h_new, self._w_heads) + self._b_heads
        return out[:, :N_ACTIONS], out[:, N_ACTIONS], h_new
