"""UL/DL wire messages and the bit counts the FBL model charges."""
from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from services.bus import packets
from services.bus.packets import WireError, decode_dl, decode_ul, encode_dl, encode_ul
from services.radio.messages import dl_bits, dl_bits_table, ul_bits, ul_bits_table


def _ul(rng, k_peers: int, d_h: int | None = 128, t: int = 5):
    ids = rng.choice(60000, size=k_peers + 1, replace=False)
    pos = rng.integers(0, 1024, size=(k_peers + 1, 2))
    hidden = None if d_h is None else rng.normal(0, 3, size=(k_peers + 1, d_h)).astype(np.float32)
    return dict(t=t, sender_id=int(ids[0]), sender_pos=pos[0], peer_ids=ids[1:], peer_pos=pos[1:], hidden=hidden)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31), k=st.integers(0, 48), t=st.integers(0, 2**32 - 1),
       d_h=st.sampled_from([None, 1, 16, 128]))
def test_ul_roundtrip_and_size(seed, k, t, d_h):
    rng = np.random.default_rng(seed)
    m = _ul(rng, k, d_h, t)
    data = encode_ul(**m)
    # the charged size is the real size, whatever the values
    assert 8 * len(data) == ul_bits(k, d_h or 0)
    p = decode_ul(data)
    assert p.t == t and p.sender_id == m["sender_id"]
    assert np.array_equal(p.sender_pos, m["sender_pos"]) and np.array_equal(p.peer_ids, m["peer_ids"])
    assert np.array_equal(p.peer_pos, m["peer_pos"].reshape(-1, 2))
    if d_h is None:
        assert p.hidden is None
    else:
        h = m["hidden"]
        step = np.abs(h).max(axis=1, keepdims=True) / 127
        assert p.hidden.shape == h.shape and p.hidden.dtype == np.float32
        assert np.all(np.abs(p.hidden - h) <= step * 0.5 + 1e-6)


def test_ul_bit_widths_documented():
    # 1256 bit alone; each peer adds 16 (id) + 32 (pos) + 8*128 (hidden) + 32 (scale) = 1104 bit + framing
    assert ul_bits(0) == 1256
    per_peer = np.diff(ul_bits_table(10))
    assert np.all((per_peer >= 1104) & (per_peer <= 1104 + 24))
    assert ul_bits(2) == 3472
    assert ul_bits(0, 0) < ul_bits(0, 128)


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31), k=st.integers(1, 49), kind=st.sampled_from(["logits", "actions"]))
def test_dl_roundtrip_and_size(seed, k, kind):
    rng = np.random.default_rng(seed)
    ids = rng.choice(60000, size=k, replace=False)
    if kind == "logits":
        lg = rng.normal(0, 2, size=(k, 5)).astype(np.float32)
        data = encode_dl(9, int(ids[0]), ids, lg)
        p = decode_dl(data)
        assert p.actions is None and p.logits.shape == (k, 5)
        y = lg - lg.max(axis=1, keepdims=True)  # sent shifted: softmax-invariant
        assert np.all(np.abs(p.logits - y) <= np.abs(y).max(axis=1, keepdims=True) / 254 + 1e-5)
        e1, e2 = np.exp(p.logits), np.exp(y)
        assert np.allclose(e1 / e1.sum(1, keepdims=True), e2 / e2.sum(1, keepdims=True), atol=0.05)
    else:
        ac = rng.integers(0, 5, size=k)
        data = encode_dl(9, int(ids[0]), ids, actions=ac)
        p = decode_dl(data)
        assert p.logits is None and np.array_equal(p.actions, ac)
    assert 8 * len(data) == dl_bits(k - 1, kind)
    assert p.t == 9 and p.receiver_id == ids[0] and np.array_equal(p.agent_ids, ids)


def test_dl_size_is_affine_in_fov():
    t = dl_bits_table(20, "logits")
    b1 = np.diff(t)
    assert np.all(b1 == b1[0]) and b1[0] == 88  # 16 id + 40 logits + 32 scale
    assert np.all(np.diff(dl_bits_table(20, "actions")) == 24)


def test_dl_masked_logits_survive():
    lg = np.array([[0.0, -np.inf, 1.5, -1e9, 2.0]], np.float32)
    p = decode_dl(encode_dl(0, 3, [3], lg))
    assert np.argmax(p.logits[0]) == 4 and np.all(np.isfinite(p.logits))
    assert p.logits[0, 1] == p.logits[0, 3] == pytest.approx(-32.0)
    assert p.logits[0, 2] == pytest.approx(-0.5, abs=0.13) and p.logits[0, 4] == 0.0
    with pytest.raises(WireError):
        encode_dl(0, 3, [3], np.array([[np.inf, 0, 0, 0, 0]], np.float32))


@pytest.mark.parametrize("bad", [
    dict(t=-1), dict(t=2**32), dict(sender_id=70000), dict(peer_ids=[1, 2], peer_pos=[[0, 0]]),
    dict(sender_pos=(0, -1)), dict(hidden=np.full((1, 4), np.nan, np.float32)),
    dict(hidden=np.zeros((2, 4), np.float32)),
])
def test_encode_bad(bad):
    m = dict(t=0, sender_id=0, sender_pos=(1, 2), peer_ids=[], peer_pos=np.zeros((0, 2)), hidden=None)
    m.update(bad)
    with pytest.raises(WireError):
        encode_ul(**m)


def test_decode_bad():
    good = encode_ul(1, 2, (3, 4), [5], [[6, 7]], np.ones((2, 8), np.float32))
    for data in (b"", b"\x00", good[:-1], good + b"\x00", b"\xc1", msgpack.packb({"a": 1}),
                 msgpack.packb([1, 1, b"xx", b"", b"", None, None])):
        with pytest.raises(WireError):
            decode_ul(data)
    wrong_version = msgpack.packb([2] + msgpack.unpackb(good)[1:])
    with pytest.raises(WireError, match="version 2"):
        decode_ul(wrong_version)
    with pytest.raises(WireError, match="kind"):
        decode_dl(good)
    with pytest.raises(WireError):
        decode_ul("not bytes")
    assert issubclass(WireError, ValueError)


@settings(max_examples=150, deadline=None)
@given(data=st.binary(max_size=300))
def test_garbage_only_raises_wire_error(data):
    for dec in (decode_ul, decode_dl):
        try:
            dec(data)
        except WireError:
            pass


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31), pos=st.integers(0, 400))
def test_mutated_bytes_only_raise_wire_error(seed, pos):
    rng = np.random.default_rng(seed)
    good = bytearray(encode_ul(**_ul(rng, 2, 16)))
    good[pos % len(good)] ^= int(rng.integers(1, 256))
    try:
        decode_ul(bytes(good))
    except WireError:
        pass


def test_version_constant():
    assert packets.VERSION == 1
    assert msgpack.unpackb(encode_dl(0, 0, [0], actions=[0]))[0] == packets.VERSION


def test_bad_scale_is_wire_error():
    good = msgpack.unpackb(encode_ul(1, 2, (3, 4), [], np.zeros((0, 2)), np.ones((1, 4), np.float32)))
    for s in (np.float32(3e38), np.float32(-1.0), np.float32(np.nan), np.float32(0.0)):
        bad = list(good)
        bad[6] = np.array([s], "<f4").tobytes()
        with np.errstate(all="raise"):
            with pytest.raises(WireError, match="scale"):
                decode_ul(msgpack.packb(bad))


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.integers(2, 40))
def test_cloud_dl_bundles_from_rows_quantized_once_are_the_per_bundle_bytes(seed, n):
    """``cloud_server.core.dl_packets`` quantizes every row once and slices it into the bundles: the
    bytes equal encoding each bundle's logits on its own (with -inf masks and a one-hot row)."""
    from cloud_server.core import dl_packets
    from services.mapf.controller import CloudView

    rng = np.random.default_rng(seed)
    logits = rng.normal(0, 3, size=(n, 5)).astype(np.float32)
    logits[rng.random((n, 5)) < 0.2] = -np.inf
    logits[:, 0] = np.where(np.isinf(logits).all(axis=1), 0.0, logits[:, 0])
    logits[0] = [-1e9, 0, -1e9, -1e9, -1e9]

    class Residual:
        mode = "residual"

        def plan(self, view):
            return logits

    answer = rng.random(n) < 0.6
    answer[0] = True
    peers = {int(a): rng.choice(n, size=rng.integers(0, min(n, 9)), replace=False) for a in np.flatnonzero(answer)}
    view = CloudView(t=3, positions=np.arange(n), last_seen=np.zeros(n, np.int64), goals=np.arange(n),
                     reported=np.ones(n, bool), answer=answer)
    out = dl_packets(3, Residual(), view, peers)
    assert sorted(out) == list(np.flatnonzero(answer))
    for a, data in out.items():
        ids = np.concatenate([[a], peers[a]]).astype(np.int64)
        assert data == encode_dl(3, a, ids, logits=logits[ids])
    with pytest.raises(WireError, match="quantized rows"):
        packets.encode_dl_quantized_batch(0, [1], [[1, 2]], np.zeros((2, 5), np.int8), np.ones(3, np.float32))


def test_belief_keeps_each_decodable_uls_peers():
    from cloud_server.core import Belief

    rng = np.random.default_rng(4)
    ul = {}
    for a in (2, 5, 7):
        m = _ul(rng, 3, None)
        m.update(sender_id=a, sender_pos=[0, a], peer_ids=[(a + 1) % 9, (a + 2) % 9, (a + 3) % 9],
                 peer_pos=[[1, 1], [1, 2], [1, 3]])
        ul[a] = encode_ul(**m)
    ul[8] = b"\x00garbage"
    b = Belief(9)
    reported, bad = b.update(1, ul, 16)
    assert bad == 1 and sorted(b.peers) == [2, 5, 7]
    for a in (2, 5, 7):
        assert np.array_equal(b.peers[a], decode_ul(ul[a]).peer_ids)
    b.update(2, {}, 16)
    assert b.peers == {}


def _mixed_uls(rng, n_packets: int, d_h: int, n_ids: int = 40):
    """UL packets of every kind one delivery can hold: paper (d_h), positions only, intents with
    and without the sender's h, another width, ids beyond the fleet, bad scales, garbage."""
    out = []
    for j in range(n_packets):
        kind = rng.integers(0, 8)
        k = int(rng.integers(0, 6))
        ids = rng.choice(n_ids + 5, size=k + 1, replace=False)  # some beyond the fleet of n_ids
        pos = rng.integers(0, 64, size=(k + 1, 2))
        base = dict(t=3, sender_id=int(ids[0]), sender_pos=pos[0], peer_ids=ids[1:], peer_pos=pos[1:])
        h = rng.normal(0, 2, size=(k + 1, d_h)).astype(np.float32)
        if kind == 0:
            out.append(encode_ul(**base))
        elif kind == 1:
            out.append(encode_ul(**base, hidden=h[:1], intents=rng.integers(0, 5, k + 1)))
        elif kind == 2:
            out.append(encode_ul(**base, intents=rng.integers(0, 5, k + 1)))
        elif kind == 3:
            out.append(encode_ul(**base, hidden=rng.normal(0, 1, (k + 1, d_h + 3)).astype(np.float32)))
        elif kind == 4:
            f = msgpack.unpackb(encode_ul(**base, hidden=h))
            f[6] = np.where(np.arange(k + 1) == k, np.float32(-1.0), np.float32(0.5)).astype("<f4").tobytes()
            out.append(msgpack.packb(f))
        elif kind == 5:
            good = bytearray(encode_ul(**base, hidden=h))
            good[int(rng.integers(0, len(good)))] ^= int(rng.integers(1, 256))
            out.append(bytes(good))
        else:
            out.append(encode_ul(**base, hidden=h))
    return out


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.integers(0, 30))
def test_ul_batch_decode_equals_decode_ul_packet_by_packet(seed, n):
    rng = np.random.default_rng(seed)
    d_h = 8
    datas = _mixed_uls(rng, n, d_h)
    b = packets.decode_ul_batch(datas, d_h)
    singles = []
    for i, data in enumerate(datas):
        try:
            singles.append((i, decode_ul(data)))
        except WireError:
            pass
    assert b.bad == n - len(singles) and b.index.tolist() == [i for i, _ in singles]
    hidden_at = dict(zip(b.hidden_rows.tolist(), b.hidden))
    for p, (_, m) in enumerate(singles):
        r0, r1 = b.start[p], b.start[p + 1]
        assert np.array_equal(b.ids[r0:r1], m.ids)
        assert np.array_equal(b.pos[r0:r1], np.concatenate([m.sender_pos[None], m.peer_pos.reshape(-1, 2)]))
        if m.intents is None:
            assert not b.has_intents[r0:r1].any() and (b.intents[r0:r1] == -1).all()
        else:
            assert b.has_intents[r0:r1].all() and np.array_equal(b.intents[r0:r1], m.intents)
        want = {} if m.hidden is None or m.hidden.shape[1] != d_h else \
            {r0 + j: m.hidden[j] for j in range(m.hidden.shape[0])}
        got = {r: hidden_at[r] for r in range(r0, r1) if r in hidden_at}
        assert sorted(got) == sorted(want)
        for r in want:
            # the same elementwise float32 product; compared within 1e-6 (values are int8 x scale)
            np.testing.assert_allclose(got[r], want[r], rtol=0, atol=1e-6)


def _belief_reference(belief, t: int, ul: dict, width: int):
    """The belief update one packet at a time (the rule :meth:`Belief.update` implements)."""
    reported = np.zeros(belief.n, bool)
    belief.intents = np.full(belief.n, -1, np.int64)
    belief.peers = {}
    bad = 0
    for key, data in sorted(ul.items()):
        try:
            msg = decode_ul(data)
        except WireError:
            bad += 1
            continue
        belief.peers[int(key)] = msg.peer_ids
        ids = msg.ids
        rc = np.concatenate([msg.sender_pos[None, :], msg.peer_pos.reshape(-1, 2)], axis=0)
        ok = (ids >= 0) & (ids < belief.n)
        belief.positions[ids[ok]] = rc[ok, 0] * width + rc[ok, 1]
        belief.last_seen[ids[ok]] = t
        reported[ids[ok]] = True
        if msg.intents is not None:
            belief.intents[ids[ok]] = msg.intents[ok]
            if msg.hidden is not None and belief.hidden is not None and ok[0] \
                    and msg.hidden.shape[1] == belief.hidden.shape[1]:
                belief.hidden[ids[0]] = msg.hidden[0]
        elif msg.hidden is not None and belief.hidden is not None and msg.hidden.shape[1] == belief.hidden.shape[1]:
            belief.hidden[ids[ok]] = msg.hidden[ok]
    return reported, bad


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**31), with_hidden=st.booleans())
def test_belief_update_equals_the_packet_by_packet_rule(seed, with_hidden):
    """Overlapping reports (an agent in several packets: the last in key order wins), every UL kind,
    ids beyond the fleet and undecodable packets, over three steps."""
    from cloud_server.core import Belief

    rng = np.random.default_rng(seed)
    n, d_h = 40, 8
    fast, ref = Belief(n, d_h if with_hidden else None), Belief(n, d_h if with_hidden else None)
    for t in range(3):
        datas = _mixed_uls(rng, int(rng.integers(0, 25)), d_h, n)
        ul = {int(k): d for k, d in zip(rng.choice(1000, size=len(datas), replace=False), datas)}
        got, want = fast.update(t, ul, 64), _belief_reference(ref, t, ul, 64)
        assert np.array_equal(got[0], want[0]) and got[1] == want[1]
        for f in ("positions", "last_seen", "intents"):
            assert np.array_equal(getattr(fast, f), getattr(ref, f)), f
        assert (fast.hidden is None) == (ref.hidden is None)
        if fast.hidden is not None:
            np.testing.assert_allclose(fast.hidden, ref.hidden, rtol=0, atol=1e-6)  # dequantized floats
        assert sorted(fast.peers) == sorted(ref.peers)
        for k in ref.peers:
            assert np.array_equal(fast.peers[k], ref.peers[k])


@settings(max_examples=30, deadline=None)
@given(seed=st.integers(0, 2**31), n=st.integers(0, 20))
def test_dl_batch_encode_equals_encode_dl_packet_by_packet(seed, n):
    rng = np.random.default_rng(seed)
    receivers = rng.choice(60000, size=n, replace=False)
    bundles = [np.concatenate([[r], rng.choice(60000, size=rng.integers(0, 9), replace=False)]) for r in receivers]
    rows = [rng.normal(0, 3, size=(len(b), 5)).astype(np.float32) for b in bundles]
    q, s = packets.quantize_logits(np.concatenate(rows) if n else np.zeros((0, 5), np.float32))
    got = packets.encode_dl_quantized_batch(7, receivers, bundles, q, s)
    o = 0
    assert len(got) == n
    for r, b, data in zip(receivers, bundles, got):
        assert data == encode_dl(7, r, b, logits=np.concatenate(rows)[o:o + len(b)])
        o += len(b)


def test_dl_batch_encode_bad_input():
    q, s = packets.quantize_logits(np.zeros((3, 5), np.float32))
    with pytest.raises(WireError, match="quantized rows"):
        packets.encode_dl_quantized_batch(0, [1, 2], [[1], [2]], q, s)
    with pytest.raises(WireError, match="bundles"):
        packets.encode_dl_quantized_batch(0, [1], [[1], [2, 3]], q, s)
    with pytest.raises(WireError, match="receiver_id"):
        packets.encode_dl_quantized_batch(0, [70000], [[1, 2, 3]], q, s)
    with pytest.raises(WireError, match="agent_ids"):
        packets.encode_dl_quantized_batch(0, [1], [[1, 2, 70000]], q, s)
