"""Versioned wire schemas for every service-mode message except the UL/DL air packets
(those are in :mod:`services.bus.packets`, since the radio charges for their exact size).

A message is a msgpack map ``{"v": VERSION, "k": KIND, ...fields}``; NumPy arrays travel as
raw bytes (msgpack ext type 1: dtype, shape, buffer). :func:`decode` checks the version, the
kind and the required fields and raises :class:`WireError` for anything else, so a receiver can
count and drop a bad message instead of crashing.

Kinds and their fields (all batched: one message per process and phase):

=========  ============================================================================
obs        t, t0 (step start, wall ns), fov_shape, rows, peers   (world -> one edge process;
           packed, see :func:`encode_obs_batch`; ``decode`` adds ``obs``, an Observation)
state      t, pos (N,), goals (N,), completed, done        (world -> channel, recorder; never the cloud)
goals      t, goals (N,)                                     (world's task manager -> cloud)
grants     t, ul_ids, ul_rbs, dl_budget                      (channel -> edges)
ulb        t, edge, packets {agent: bytes}, sent_ns          (edge -> channel)
ulrx       t, packets {agent: bytes}, answer (ids), expect   (channel -> cloud)
dltx       t, packets {agent: bytes}, compute_s              (cloud -> channel)
dl         t, packets {agent: bytes}                          (channel -> one edge process)
intent     t, edge, ids, actions, dl_ok (ids), compute_s     (edge -> world)
d2d        t, edge, ids, hidden (float32, lossless)          (edge -> the edges hosting FOV peers of
           its agents, on ``d2d/<receiving edge>``: the h_t the receiver's ULs carry for them)
metrics    t, fields...                                       (any -> recorder / launcher)
control    cmd ("start" | "quit" | ...), args                 (launcher -> all)
=========  ============================================================================
"""
from __future__ import annotations

import msgpack
import numpy as np

from services.mapf.controller import Observation

VERSION = 2  # 2: observations travel as packed per-agent rows (one buffer, not 11 arrays)
MAX_MESSAGE_BYTES = 16 * 2**20


class Kind:
    """The message kinds (a message's ``k``), one name each: what the role loops dispatch on."""
    OBS = "obs"
    STATE = "state"
    GOALS = "goals"
    GRANTS = "grants"
    ULB = "ulb"
    ULRX = "ulrx"
    DLTX = "dltx"
    DL = "dl"
    INTENT = "intent"
    D2D = "d2d"
    METRICS = "metrics"
    CONTROL = "control"


REQUIRED = {
    Kind.OBS: ("t", "t0", "fov_shape", "rows", "peers"),
    Kind.STATE: ("t", "pos", "goals", "completed", "done"),
    Kind.GOALS: ("t", "goals"),
    Kind.GRANTS: ("t", "ul_ids", "ul_rbs"),
    Kind.ULB: ("t", "edge", "packets"),
    Kind.ULRX: ("t", "packets", "answer"),
    Kind.DLTX: ("t", "packets", "compute_s"),
    Kind.DL: ("t", "packets"),
    Kind.INTENT: ("t", "edge", "ids", "actions"),
    Kind.D2D: ("t", "edge", "ids", "hidden"),
    Kind.METRICS: ("t",),
    Kind.CONTROL: ("cmd",),
}


class WireError(ValueError):
    """An undecodable, oversized, wrong-version or wrong-kind message."""


def _ext(a: np.ndarray) -> msgpack.ExtType:
    return msgpack.ExtType(1, msgpack.packb((a.dtype.str, a.shape, a.tobytes()), use_bin_type=True))


def _default(obj):
    if isinstance(obj, np.ndarray):
        return _ext(obj)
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
    for name, value in fields.items():  # top-level arrays framed here: no call back from msgpack
        if type(value) is np.ndarray:
            fields[name] = _ext(value)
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
    for name in REQUIRED[kind]:
        if name not in msg:
            raise WireError(f"{kind} message lacks field {name!r}")
    if kind == Kind.OBS:
        msg["obs"] = _unpack_obs(msg)
    return msg


# ---------------------------------------------------------------- observations, packed
# An edge's observations are a block of contiguous agents, so the world lays every agent's
# fixed-size fields out as one structured row and each edge's message is two slices of two
# buffers: its rows and its agents' FOV peers (id, cell). Encoding 64 edges' messages then costs
# ~0.2 ms instead of ~2 ms for 11 separately framed arrays each.
_OBS_DTYPES: dict[tuple, np.dtype] = {}
_PEER_DTYPE = np.dtype("<i8")


def obs_row_dtype(fov_shape) -> np.dtype:
    """The per-agent row layout for a FOV of ``fov_shape`` (channels, F, F); cached per shape.
    Raises ValueError or TypeError for a shape that is not three sizes in 1..64."""
    dt = _OBS_DTYPES.get(tuple(fov_shape))
    if dt is None:
        key = tuple(int(x) for x in fov_shape)
        if len(key) != 3 or min(key) < 1 or max(key) > 64:
            raise ValueError(f"fov_shape {list(key)}: expected three sizes in 1..64")
        dt = np.dtype([("id", "<i8"), ("pos", "<i8"), ("goal", "<i8"), ("fov", "<f4", key),
                       ("goal_vec", "<f4", (2,)), ("coords", "<f4", (2,)), ("mask", "?", (5,)),
                       ("npeers", "<i4")])
        _OBS_DTYPES[key] = dt
    return dt


def encode_obs_batch(t: int, t0: int, obs, parts, dilation: float | None = None) -> list[bytes]:
    """One ``obs`` message per contiguous block of agents (``parts``: ranges over ``obs`` rows);
    ``dilation``: the step's K (time dilation), carried as ``dilation``."""
    fov_shape = list(obs.fov.shape[1:])
    rows = np.empty(obs.n, obs_row_dtype(fov_shape))
    rows["id"], rows["pos"], rows["goal"] = obs.agent_ids, obs.positions, obs.goals
    rows["fov"], rows["goal_vec"], rows["coords"], rows["mask"] = obs.fov, obs.goal_vec, obs.coords, obs.mask
    ptr = obs.peer_ptr
    rows["npeers"] = np.diff(ptr)
    peer_pos = obs.peer_pos if obs.peer_pos is not None else np.full(len(obs.peers), -1, np.int64)
    peers = np.empty((len(obs.peers), 2), _PEER_DTYPE)
    peers[:, 0], peers[:, 1] = obs.peers, peer_pos
    out = []
    for r in parts:
        a, b = int(ptr[r.start]), int(ptr[r.stop])
        m = {"v": VERSION, "k": Kind.OBS, "t": int(t), "t0": int(t0), "fov_shape": fov_shape,
             "rows": rows[r.start:r.stop].tobytes(), "peers": peers[a:b].tobytes()}
        if dilation is not None:
            m["dilation"] = float(dilation)
        out.append(msgpack.packb(m, use_bin_type=True))
    return out


def _unpack_obs(msg: dict):
    try:
        dt = obs_row_dtype(msg["fov_shape"])
        raw, praw = msg["rows"], msg["peers"]
        if not isinstance(raw, bytes) or not isinstance(praw, bytes):
            raise ValueError
    except (TypeError, ValueError):
        raise WireError("obs message: bad fov_shape, rows or peers") from None
    if len(raw) % dt.itemsize or len(praw) % (2 * _PEER_DTYPE.itemsize):
        raise WireError(f"obs message: {len(raw)} row bytes or {len(praw)} peer bytes do not fit the layout")
    # Read-only views into the message (no copies): controllers never write to observations.
    rows = np.frombuffer(raw, dt)
    peers = np.frombuffer(praw, _PEER_DTYPE).reshape(-1, 2)
    npeers = rows["npeers"]
    ptr = np.zeros(len(rows) + 1, np.int64)
    np.cumsum(npeers, out=ptr[1:])
    if ptr[-1] != len(peers) or (len(rows) and npeers.min() < 0):
        raise WireError("obs message: peer counts do not match the peer list")
    return Observation(int(msg["t"]), rows["id"], rows["pos"], rows["goal"], rows["fov"],
                       rows["goal_vec"], rows["coords"], rows["mask"], ptr, peers[:, 0], peers[:, 1])
