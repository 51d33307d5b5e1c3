"""Versioned wire schemas for every service-mode message except the UL/DL air packets
(those are in :mod:`services.bus.packets`, since the radio charges for their exact size).

A message is a msgpack map ``{"v": VERSION, "k": KIND, ...fields}``; NumPy arrays travel as
raw bytes (msgpack ext type 1: dtype, shape, buffer). :func:`decode` checks the version, the
kind and the required fields and raises :class:`WireError` for anything else, so a receiver can
count and drop a bad message instead of crashing.

Kinds and their fields (all batched: one message per process and phase):

=========  ============================================================================
obs        t, t0 (step start, wall ns), ids, pos, goals, fov, goal_vec, coords, mask,
           peer_ptr, peers, peer_pos   (world -> one edge process)
state      t, pos (N,), goals (N,), completed, done        (world -> channel, recorder)
grants     t, ul_ids, ul_rbs, dl_budget                      (channel -> edges)
ulb        t, edge, packets {agent: bytes}, sent_ns          (edge -> channel)
ulrx       t, packets {agent: bytes}, answer (ids), expect   (channel -> cloud)
dltx       t, packets {agent: bytes}, compute_s              (cloud -> channel)
dl         t, packets {agent: bytes}                          (channel -> one edge process)
intent     t, edge, ids, actions, dl_ok (ids), compute_s     (edge -> world)
d2d        t, edge, ids, hidden                               (edge -> edges, lossless)
metrics    t, fields...                                       (any -> recorder / launcher)
control    cmd ("start" | "quit" | ...), args                 (launcher -> all)
=========  ============================================================================
"""
from __future__ import annotations

import msgpack
import numpy as np

VERSION = 1
MAX_MESSAGE_BYTES = 16 * 2**20

REQUIRED = {
    "obs": ("t", "t0", "ids", "pos", "goals", "fov", "goal_vec", "coords", "mask", "peer_ptr", "peers", "peer_pos"),
    "state": ("t", "pos", "goals", "completed", "done"),
    "grants": ("t", "ul_ids", "ul_rbs"),
    "ulb": ("t", "edge", "packets"),
    "ulrx": ("t", "packets", "answer"),
    "dltx": ("t", "packets", "compute_s"),
    "dl": ("t", "packets"),
    "intent": ("t", "edge", "ids", "actions"),
    "d2d": ("t", "edge", "ids", "hidden"),
    "metrics": ("t",),
    "control": ("cmd",),
}


class WireError(ValueError):
    """An undecodable, oversized, wrong-version or wrong-kind message."""


def _default(obj):
    if isinstance(obj, np.ndarray):
        a = np.ascontiguousarray(obj)
        return msgpack.ExtType(1, msgpack.packb((a.dtype.str, a.shape, a.tobytes()), use_bin_type=True))
    if isinstance(obj, np.generic):
        return obj.item()
    raise TypeError(f"cannot encode {type(obj).__name__}")


def _ext_hook(code, data):
    if code == 1:
        dtype, shape, buf = msgpack.unpackb(data, raw=False)
        return np.frombuffer(buf, dtype=np.dtype(dtype)).reshape(shape)
    return msgpack.ExtType(code, data)


def encode(kind: str, **fields) -> bytes:
    if kind not in REQUIRED:
        raise ValueError(f"unknown message kind {kind!r}")
    fields["v"] = VERSION
    fields["k"] = kind
    return msgpack.packb(fields, default=_default, use_bin_type=True)


def decode(data: bytes, expect: str | None = None) -> dict:
    if len(data) > MAX_MESSAGE_BYTES:
        raise WireError(f"message of {len(data)} bytes exceeds {MAX_MESSAGE_BYTES}")
    try:
        msg = msgpack.unpackb(data, ext_hook=_ext_hook, raw=False, strict_map_key=False)
    except Exception as e:  # msgpack raises several unrelated types for garbage
        raise WireError(f"undecodable message ({type(e).__name__})") from None
    if not isinstance(msg, dict):
        raise WireError("message is not a map")
    if msg.get("v") != VERSION:
        raise WireError(f"wire version {msg.get('v')!r}, expected {VERSION}")
    kind = msg.get("k")
    if kind not in REQUIRED or (expect is not None and kind != expect):
        raise WireError(f"unexpected message kind {kind!r}")
    missing = [f for f in REQUIRED[kind] if f not in msg]
    if missing:
        raise WireError(f"{kind} message lacks field {missing[0]!r}")
    return msg
