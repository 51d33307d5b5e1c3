"""UL and DL wire messages: the exact bytes service mode sends, and what the FBL model charges for.

Both are msgpack arrays whose NumPy payloads travel as raw little-endian bytes. Every scalar
header is packed into a fixed-width binary field, so a message's size depends only on its
shape (peer count, hidden size, payload kind), never on the values: that is what lets
:mod:`services.radio.messages` cache the bit count per peer count while still charging
``8 * len(encode_...(...))`` exactly.

UL (edge -> cloud), ``k = 1 + #FOV peers`` agents (the sender first)::

    [VERSION, KIND_UL, header, ids, pos, hidden_q | nil, scales | nil]
    header  <IH   t (uint32), d_h (uint16; 0 when no hidden state)          48 bit
    ids     <u2   k agent ids (sender, then peers)                        16 bit / agent
    pos     <u2   k x (row, col) grid positions                           32 bit / agent
    hidden  i1    k x d_h hidden components, int8 (q = round(h / s))       8 bit / component
    scales  <f4   k per-vector scales s = max|h| / 127 (float32)          32 bit / agent

so with d_h = 128 an agent costs 16 + 32 + 1024 + 32 = 1104 bit plus a few bytes of msgpack
framing (array / bin headers).

An intents UL (``--ul-content intents``) appends one field, the k pre-sampled local intents
packed 3 bits each (``ceil(3 k / 8)`` bytes, big-endian bit order, sender first)::

    [VERSION, KIND_UL, header, ids, pos, hidden_q | nil, scales | nil, intents]

and its hidden payload, when present, is the sender's own row only (1 x d_h). A paper or
positions UL has no intents field, so its bytes are exactly the 7-field packet above.

DL (cloud -> edge), ``k = 1 + #FOV peers`` agents (the receiver first)::

    [VERSION, KIND_DL, header, ids, payload, scales | nil]
    header  <IHB  t (uint32), receiver id (uint16), payload kind (0 actions, 1 logits)  56 bit
    ids     <u2   k agent ids                                             16 bit / agent
    payload       actions: k uint8 (8 bit / agent); logits: k x 5 int8 (40 bit / agent)
    scales  <f4   logits only: k per-row scales (32 bit / agent)

Logits travel shifted so each row's maximum is 0 (softmax and argmax are invariant to a
per-row shift, so override and residual use are unchanged), floored at -32 (``-inf`` masks
and ``-1e9`` one-hot fillers map there), and int8-quantized per row like hidden states
(NaN and +inf are refused). Ids must fit uint16 and positions uint16; ``t`` must fit uint32.
Decoding malformed bytes, a wrong kind or a wrong version raises :class:`WireError`.
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

import msgpack
import numpy as np

VERSION = 1
KIND_UL = 1
KIND_DL = 2
PAYLOAD_ACTIONS = 0
PAYLOAD_LOGITS = 1
N_ACTIONS = 5
INTENT_BITS = 3  # an action index 0..4 fits 3 bits

_UL_HDR = struct.Struct("<IH")
_DL_HDR = struct.Struct("<IHB")
_U16_MAX = 0xFFFF
_U32_MAX = 0xFFFFFFFF


class WireError(ValueError):
    """A message that cannot be encoded or decoded (malformed, wrong version, out of range)."""


@dataclass
class UlPacket:
    t: int
    sender_id: int
    sender_pos: np.ndarray  # (2,) int64 row, col
    peer_ids: np.ndarray  # (k-1,) int64
    peer_pos: np.ndarray  # (k-1, 2) int64
    hidden: np.ndarray | None  # (k, d_h) float32 dequantized (sender first; (1, d_h) with intents), or None
    intents: np.ndarray | None = None  # (k,) int64 pre-sampled local intents (sender first), intents ULs only

    @property
    def ids(self) -> np.ndarray:
        return np.concatenate([[self.sender_id], self.peer_ids]).astype(np.int64)


@dataclass
class DlPacket:
    t: int
    receiver_id: int
    agent_ids: np.ndarray  # (k,) int64
    logits: np.ndarray | None  # (k, 5) float32 dequantized, when the payload is logits
    actions: np.ndarray | None  # (k,) int64, when the payload is actions


def _check_uint(name: str, v: int, hi: int) -> int:
    try:
        iv = int(v)
    except (TypeError, ValueError):
        raise WireError(f"{name}: must be an integer, got {v!r}") from None
    if iv != v or not 0 <= iv <= hi:
        raise WireError(f"{name}: must be an integer in [0, {hi}], got {v!r}")
    return iv


def _u16_array(name: str, a, shape_tail: tuple = ()) -> np.ndarray:
    arr = np.asarray(a)
    if arr.size == 0:
        return np.zeros((0,) + shape_tail, dtype="<u2")
    if not np.issubdtype(arr.dtype, np.integer):
        if not np.all(np.isfinite(arr)) or not np.all(arr == np.round(arr)):
            raise WireError(f"{name}: must be integers")
    if arr.min() < 0 or arr.max() > _U16_MAX:
        raise WireError(f"{name}: values must be in [0, {_U16_MAX}]")
    return arr.astype("<u2")


def quantize_rows(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """int8 quantization with one float32 scale per row: ``q = round(x / s)``, ``s = max|x| / 127``
    over the finite entries (``s = 1`` for an all-zero row); +/-inf saturate to +/-127."""
    x = np.asarray(x, dtype=np.float32)
    if np.isnan(x).any():
        raise WireError("payload: NaN cannot be encoded")
    fin = np.where(np.isfinite(x), np.abs(x), 0.0)
    amax = fin.max(axis=1) if x.shape[1] else np.zeros(x.shape[0], np.float32)
    scale = np.where(amax > 0, amax / 127.0, 1.0).astype(np.float32)
    scale = np.maximum(scale, np.finfo(np.float32).tiny)  # denormal rows: never a zero scale
    with np.errstate(invalid="ignore", over="ignore"):
        q = np.clip(np.rint(x / scale[:, None]), -127, 127).astype(np.int8)
    return q, scale


LOGIT_FLOOR = 32.0


def quantize_logits(x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Logits are softmax-invariant to a per-row shift, so a row is sent as ``x - max(x)``
    floored at ``-LOGIT_FLOOR`` (``-inf`` masks and ``-1e9`` one-hot fillers become the floor,
    probability ~1e-14), then int8-quantized with one float32 scale per row."""
    x = np.asarray(x, dtype=np.float32)
    if np.isnan(x).any():
        raise WireError("logits: NaN cannot be encoded")
    fin = np.isfinite(x)
    if np.any(x == np.inf):
        raise WireError("logits: +inf cannot be encoded")
    top = np.where(fin, x, -np.inf).max(axis=1, keepdims=True) if x.shape[1] else np.zeros((x.shape[0], 1))
    top = np.where(np.isfinite(top), top, 0.0)
    with np.errstate(invalid="ignore", over="ignore"):
        y = np.maximum(np.where(fin, x - top, -LOGIT_FLOOR), -LOGIT_FLOOR).astype(np.float32)
    return quantize_rows(y)


def _dequantize(q: np.ndarray, scale: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(``q * s`` per row, which rows are well formed): a scale no encoder produces (not finite
    and > 0, or overflowing) marks its row malformed."""
    s = scale.astype(np.float32)
    with np.errstate(over="ignore", invalid="ignore"):
        out = (q.astype(np.float32) * s[:, None]).astype(np.float32)
        ok = np.isfinite(s) & (s > 0) & np.isfinite(out).all(axis=1)
    return out, ok


def dequantize_rows(q: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """``q * s`` per row; a malformed row (:func:`_dequantize`) makes the message malformed."""
    out, ok = _dequantize(q, scale)
    if not ok.all():
        raise WireError("wire: bad quantization scale")
    return out


def pack_intents(intents) -> bytes:
    """k action indices in [0, 4] -> ``ceil(3 k / 8)`` bytes, 3 bits each, most significant first."""
    a = np.asarray(intents)
    if a.ndim != 1 or (a.size and (not np.issubdtype(a.dtype, np.integer) or a.min() < 0 or a.max() >= N_ACTIONS)):
        raise WireError(f"intents: must be integers in [0, {N_ACTIONS - 1}]")
    bits = ((a.astype(np.uint8)[:, None] >> np.arange(INTENT_BITS - 1, -1, -1, dtype=np.uint8)) & 1).ravel()
    return np.packbits(bits).tobytes()


def unpack_intents(data: bytes, k: int) -> np.ndarray:
    if len(data) != (INTENT_BITS * k + 7) // 8:
        raise WireError(f"wire: field intents has {len(data)} bytes for {k} agents")
    bits = np.unpackbits(np.frombuffer(data, np.uint8))[:INTENT_BITS * k].reshape(k, INTENT_BITS)
    a = (bits.astype(np.int64) << np.arange(INTENT_BITS - 1, -1, -1)).sum(axis=1)
    if k and a.max() >= N_ACTIONS:
        raise WireError("wire: intent out of range")
    return a


def encode_ul(t: int, sender_id: int, sender_pos, peer_ids, peer_pos, hidden=None, intents=None) -> bytes:
    """One UL packet. ``sender_pos``: (row, col); ``peer_ids``: (k-1,); ``peer_pos``: (k-1, 2);
    ``hidden``: (k, d_h) float32 (sender first) or None; ``intents``: (k,) pre-sampled actions
    (sender first) for an intents UL, whose ``hidden`` is then the sender's own (1, d_h) or None."""
    t = _check_uint("t", t, _U32_MAX)
    ids = _u16_array("peer_ids", np.concatenate([[_check_uint("sender_id", sender_id, _U16_MAX)],
                                                  np.asarray(peer_ids, dtype=np.int64).ravel()]))
    k = ids.shape[0]
    sp = np.asarray(sender_pos).reshape(-1)
    if sp.shape != (2,):
        raise WireError("sender_pos: must be (row, col)")
    pp = np.asarray(peer_pos).reshape(-1, 2) if np.asarray(peer_pos).size else np.zeros((0, 2), np.int64)
    if pp.shape[0] != k - 1:
        raise WireError(f"peer_pos: {pp.shape[0]} positions for {k - 1} peers")
    pos = _u16_array("positions", np.concatenate([sp[None, :], pp], axis=0), (2,))
    if hidden is None:
        d_h, qb, sb = 0, None, None
    else:
        h = np.asarray(hidden, dtype=np.float32)
        rows = k if intents is None else 1
        if h.ndim != 2 or h.shape[0] != rows:
            raise WireError(f"hidden: must be ({rows}, d_h), got {h.shape}")
        d_h = _check_uint("hidden d_h", h.shape[1], _U16_MAX)
        q, s = quantize_rows(h)
        qb, sb = q.tobytes(), s.astype("<f4").tobytes()
    hdr = _UL_HDR.pack(t, d_h)
    fields = [VERSION, KIND_UL, hdr, ids.tobytes(), pos.tobytes(), qb, sb]
    if intents is not None:
        it = np.asarray(intents).reshape(-1)
        if it.shape != (k,):
            raise WireError(f"intents: must be ({k},) for {k} agents, got {it.shape}")
        fields.append(pack_intents(it))
    return msgpack.packb(fields, use_bin_type=True)


def encode_dl(t: int, receiver_id: int, agent_ids, logits=None, actions=None) -> bytes:
    """One DL packet for ``receiver_id`` covering ``agent_ids`` (the receiver and its FOV peers):
    either ``logits`` (k, 5) float32 (residual or override logits) or ``actions`` (k,) ints.
    A 2-D array passed as ``logits`` and a 1-D integer array as ``actions`` are both accepted
    positionally (``encode_dl(t, r, ids, x)`` dispatches on ``x.ndim``)."""
    t = _check_uint("t", t, _U32_MAX)
    rid = _check_uint("receiver_id", receiver_id, _U16_MAX)
    ids = _u16_array("agent_ids", np.asarray(agent_ids, dtype=np.int64).ravel())
    k = ids.shape[0]
    if logits is not None and actions is None and np.asarray(logits).ndim == 1:
        logits, actions = None, logits
    if (logits is None) == (actions is None):
        raise WireError("payload: give exactly one of logits or actions")
    if logits is not None:
        lg = np.asarray(logits, dtype=np.float32)
        if lg.shape != (k, N_ACTIONS):
            raise WireError(f"logits: must be ({k}, {N_ACTIONS}), got {lg.shape}")
        q, s = quantize_logits(lg)
        return _pack_dl(t, rid, ids.tobytes(), PAYLOAD_LOGITS, q.tobytes(), s.astype("<f4").tobytes())
    else:
        ac = np.asarray(actions)
        if ac.shape != (k,):
            raise WireError(f"actions: must be ({k},), got {ac.shape}")
        if k and (not np.issubdtype(ac.dtype, np.integer) or ac.min() < 0 or ac.max() >= N_ACTIONS):
            raise WireError(f"actions: must be integers in [0, {N_ACTIONS - 1}]")
        return _pack_dl(t, rid, ids.tobytes(), PAYLOAD_ACTIONS, ac.astype(np.uint8).tobytes(), None)


def encode_dl_quantized_batch(t: int, receivers, bundles, q: np.ndarray, scale: np.ndarray) -> list[bytes]:
    """Logits DL packets of many receivers at once: packet j is for ``receivers[j]`` and carries
    the agents ``bundles[j]``; ``q`` (R, 5) int8 and ``scale`` (R,) are the rows of every bundle
    in turn (R = the bundles' total length), quantized by :func:`quantize_logits`: the cloud
    quantizes every row once per step. The same bytes as ``encode_dl(t, r, ids, logits=...)`` of
    those rows packet by packet (tested), with the checks and the byte conversions done once for
    the whole step instead of per packet."""
    t = _check_uint("t", t, _U32_MAX)
    rids = [_check_uint("receiver_id", r, _U16_MAX) for r in receivers]
    if len(bundles) != len(rids):
        raise WireError(f"bundles: {len(bundles)} for {len(rids)} receivers")
    if not rids:
        return []
    lens = [len(b) for b in bundles]
    ids = _u16_array("agent_ids", np.concatenate([np.asarray(b, np.int64).ravel() for b in bundles]))
    q, scale = np.asarray(q), np.asarray(scale)
    if q.dtype != np.int8 or q.shape != (len(ids), N_ACTIONS) or scale.shape != (len(ids),):
        raise WireError(f"logits: quantized rows must be ({len(ids)}, {N_ACTIONS}) int8 with ({len(ids)},) scales")
    ids_b, q_b, s_b = ids.tobytes(), q.tobytes(), scale.astype("<f4").tobytes()
    out = []
    o = 0
    for rid, k in zip(rids, lens):
        out.append(_pack_dl(t, rid, ids_b[2 * o:2 * (o + k)], PAYLOAD_LOGITS, q_b[N_ACTIONS * o:N_ACTIONS * (o + k)],
                            s_b[4 * o:4 * (o + k)]))
        o += k
    return out


def _pack_dl(t: int, rid: int, ids_b: bytes, kind: int, payload: bytes, sb: bytes | None) -> bytes:
    hdr = _DL_HDR.pack(t, rid, kind)
    return msgpack.packb([VERSION, KIND_DL, hdr, ids_b, payload, sb], use_bin_type=True)


def _unpack(data: bytes, kind: int, n_fields: int | tuple[int, ...]) -> list:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WireError(f"wire: expected bytes, got {type(data).__name__}")
    try:
        msg = msgpack.unpackb(bytes(data), raw=False, use_list=True, strict_map_key=True)
    except Exception as e:  # msgpack raises several unrelated exception types on garbage
        raise WireError(f"wire: malformed message ({type(e).__name__})") from None
    if not isinstance(msg, list) or len(msg) < 2:
        raise WireError("wire: malformed message (not a packet array)")
    if msg[0] != VERSION or isinstance(msg[0], bool):
        raise WireError(f"wire: version {msg[0]!r}, expected {VERSION}")
    if msg[1] != kind or isinstance(msg[1], bool):
        raise WireError(f"wire: message kind {msg[1]!r}, expected {kind}")
    allowed = (n_fields,) if isinstance(n_fields, int) else n_fields
    if len(msg) not in allowed:
        raise WireError(f"wire: malformed message ({len(msg)} fields, expected {' or '.join(map(str, allowed))})")
    return msg


def _bin(name: str, v, size: int | None = None) -> bytes:
    if not isinstance(v, bytes):
        raise WireError(f"wire: field {name} must be bytes")
    if size is not None and len(v) != size:
        raise WireError(f"wire: field {name} has {len(v)} bytes, expected {size}")
    return v


def _ul_fields(data: bytes):
    """A UL packet's checked fields, not yet converted: (t, d_h, k rows, ids bytes, pos bytes,
    intents (k,) or None, hidden int8 bytes or None, scale bytes or None). Its hidden payload has
    one row per agent, or the sender's row alone in an intents UL."""
    msg = _unpack(data, KIND_UL, (7, 8))
    t, d_h = _UL_HDR.unpack(_bin("header", msg[2], _UL_HDR.size))
    ids_b = _bin("ids", msg[3])
    if len(ids_b) % 2 or len(ids_b) == 0:
        raise WireError("wire: field ids has a bad length")
    k = len(ids_b) // 2
    pos_b = _bin("pos", msg[4], 4 * k)
    intents = unpack_intents(_bin("intents", msg[7]), k) if len(msg) == 8 else None
    rows = k if intents is None else 1
    if d_h == 0:
        if msg[5] is not None or msg[6] is not None:
            raise WireError("wire: hidden payload present with d_h = 0")
        return t, d_h, k, ids_b, pos_b, intents, None, None
    return t, d_h, k, ids_b, pos_b, intents, _bin("hidden", msg[5], rows * d_h), _bin("scales", msg[6], 4 * rows)


def decode_ul(data: bytes) -> UlPacket:
    t, d_h, k, ids_b, pos_b, intents, q_b, s_b = _ul_fields(data)
    ids = np.frombuffer(ids_b, dtype="<u2").astype(np.int64)
    pos = np.frombuffer(pos_b, dtype="<u2").astype(np.int64).reshape(k, 2)
    hidden = None
    if q_b is not None:
        hidden = dequantize_rows(np.frombuffer(q_b, dtype=np.int8).reshape(-1, d_h), np.frombuffer(s_b, dtype="<f4"))
    return UlPacket(int(t), int(ids[0]), pos[0].copy(), ids[1:].copy(), pos[1:].copy(), hidden, intents)


@dataclass
class UlBatch:
    """UL packets decoded together (:func:`decode_ul_batch`): the rows of every packet that
    decodes, concatenated in the order given; packet p's rows are ``start[p]:start[p + 1]``,
    its sender first."""

    index: np.ndarray  # (P,) position in the input of each packet that decoded
    bad: int  # packets that did not (those decode_ul refuses)
    start: np.ndarray  # (P + 1,) row offsets
    ids: np.ndarray  # (R,) int64
    pos: np.ndarray  # (R, 2) int64 row, col
    intents: np.ndarray  # (R,) int64 pre-sampled intents, -1 in packets without an intents field
    has_intents: np.ndarray  # (R,) bool: the row's packet is an intents UL
    hidden_rows: np.ndarray  # (H,) increasing row indices whose hidden state of width d_h came along
    hidden: np.ndarray  # (H, d_h) float32 dequantized, rows of hidden_rows


def decode_ul_batch(datas, d_h: int) -> UlBatch:
    """Decode many UL packets at once: the same values as :func:`decode_ul` packet by packet
    (tested), in one concatenation and one dequantization instead of ~20 small NumPy calls per
    packet (the cloud's belief update of ~130 packets took ~6 ms in those). A packet that
    :func:`decode_ul` refuses is counted in ``bad`` and left out. Hidden states of a width other
    than ``d_h`` are checked but not returned (the caller keeps one width)."""
    d_h = int(d_h)
    index, ks, ids_b, pos_b, intents, q_b, s_b, h_first = [], [], [], [], [], [], [], []
    bad = 0
    for i, data in enumerate(datas):
        try:
            _, dh, k, ib, pb, it, qb, sb = _ul_fields(data)
            if qb is not None and dh != d_h:  # checked as decode_ul would, not kept
                dequantize_rows(np.frombuffer(qb, np.int8).reshape(-1, dh), np.frombuffer(sb, "<f4"))
                qb = sb = None
        except WireError:
            bad += 1
            continue
        index.append(i)
        ks.append(k)
        ids_b.append(ib)
        pos_b.append(pb)
        intents.append(it)
        q_b.append(qb)
        s_b.append(sb)
        h_first.append(it is not None)
    p = len(index)
    k_arr = np.asarray(ks, np.int64)
    keep = np.ones(p, bool)
    carries = np.array([q is not None for q in q_b], bool)
    rows_of = np.where(np.asarray(h_first, bool), 1, k_arr)
    hid = np.zeros((0, d_h), np.float32)
    if carries.any():
        q = np.frombuffer(b"".join(b for b in q_b if b is not None), np.int8).reshape(-1, d_h)
        hid, row_ok = _dequantize(q, np.frombuffer(b"".join(b for b in s_b if b is not None), "<f4"))
        if not row_ok.all():  # the packets decode_ul would refuse ("bad quantization scale")
            owner = np.repeat(np.flatnonzero(carries), rows_of[carries])
            keep[owner[~row_ok]] = False
            hid = hid[keep[owner]]
    if not keep.all():
        bad += int((~keep).sum())
        sel = np.flatnonzero(keep)
        index, k_arr, carries, rows_of = [index[j] for j in sel], k_arr[sel], carries[sel], rows_of[sel]
        ids_b, pos_b, intents = [ids_b[j] for j in sel], [pos_b[j] for j in sel], [intents[j] for j in sel]
        h_first = [h_first[j] for j in sel]
    start = np.zeros(len(index) + 1, np.int64)
    np.cumsum(k_arr, out=start[1:])
    ids = np.frombuffer(b"".join(ids_b), "<u2").astype(np.int64)
    pos = np.frombuffer(b"".join(pos_b), "<u2").astype(np.int64).reshape(-1, 2)
    has_int = np.repeat(np.asarray(h_first, bool), k_arr)
    it_rows = np.full(len(ids), -1, np.int64)
    if has_int.any():
        it_rows[has_int] = np.concatenate([a for a in intents if a is not None])
    # hidden rows: every row of a packet carrying one per agent, the sender's row of an intents UL
    firsts = start[:-1][carries]
    spans = rows_of[carries]
    hidden_rows = (np.repeat(firsts - np.concatenate([[0], np.cumsum(spans)[:-1]]), spans)
                   + np.arange(int(spans.sum()))) if len(firsts) else np.zeros(0, np.int64)
    return UlBatch(np.asarray(index, np.int64), bad, start, ids, pos, it_rows, has_int,
                   hidden_rows.astype(np.int64), hid)


def decode_dl(data: bytes) -> DlPacket:
    msg = _unpack(data, KIND_DL, 6)
    t, rid, kind = _DL_HDR.unpack(_bin("header", msg[2], _DL_HDR.size))
    ids_b = _bin("ids", msg[3])
    if len(ids_b) % 2:
        raise WireError("wire: field ids has a bad length")
    k = len(ids_b) // 2
    ids = np.frombuffer(ids_b, dtype="<u2").astype(np.int64)
    if kind == PAYLOAD_LOGITS:
        q = np.frombuffer(_bin("payload", msg[4], k * N_ACTIONS), dtype=np.int8).reshape(k, N_ACTIONS)
        s = np.frombuffer(_bin("scales", msg[5], 4 * k), dtype="<f4")
        return DlPacket(int(t), int(rid), ids, dequantize_rows(q, s), None)
    if kind == PAYLOAD_ACTIONS:
        a = np.frombuffer(_bin("payload", msg[4], k), dtype=np.uint8).astype(np.int64)
        if msg[5] is not None:
            raise WireError("wire: scales present in an actions payload")
        if k and a.max() >= N_ACTIONS:
            raise WireError("wire: action out of range")
        return DlPacket(int(t), int(rid), ids, None, a)
    raise WireError(f"wire: unknown DL payload kind {kind}")
