"""Bits on the air: UL/DL message sizes measured from the real wire encoding.

Sizes come from encoding a message of the given shape with :mod:`services.bus.packets`
(whose sizes depend on shape only), so the FBL model charges exactly ``8 * len(bytes)`` of
what service mode sends. Cached per (peer count, hidden size / payload kind).

With the default d_h = 128 (see the bit widths in ``services/bus/packets.py``):
UL = 1256 bit alone, +1112 to +1120 bit per FOV peer (3472 bit with 2 peers);
DL logits = 160 + 88 bit per agent; DL actions = 144 + 24 bit per agent (small packets).
"""
from __future__ import annotations

from functools import lru_cache

import numpy as np

from services.bus import packets

MAX_PEERS = 1024


UL_CONTENTS = ("paper", "intents", "positions")


@lru_cache(maxsize=4096)
def ul_bits(num_peers: int, hidden_dim: int = 128, content: str = "paper") -> int:
    """Bits of a UL packet from a sender with ``num_peers`` FOV peers (``hidden_dim`` 0: no hidden).
    ``content``: ``paper`` (everyone's hidden state), ``intents`` (everyone's 3-bit intent, the
    sender's own hidden state when ``hidden_dim``), ``positions`` (no hidden, no intents)."""
    k = int(num_peers) + 1
    if content not in UL_CONTENTS:
        raise ValueError(f"ul_content: must be one of {', '.join(UL_CONTENTS)}, got {content!r}")
    intents = np.zeros(k, np.int64) if content == "intents" else None
    rows = 1 if content == "intents" else k
    hidden = np.zeros((rows, hidden_dim), np.float32) if hidden_dim and content != "positions" else None
    data = packets.encode_ul(0, 0, (0, 0), np.zeros(k - 1, np.int64), np.zeros((k - 1, 2), np.int64), hidden,
                             intents)
    return 8 * len(data)


@lru_cache(maxsize=4096)
def dl_bits(num_peers: int, payload: str = "logits") -> int:
    """Bits of a DL packet for a receiver with ``num_peers`` FOV peers (``payload``: logits | actions)."""
    k = int(num_peers) + 1
    ids = np.zeros(k, np.int64)
    if payload == "logits":
        data = packets.encode_dl(0, 0, ids, logits=np.zeros((k, packets.N_ACTIONS), np.float32))
    elif payload == "actions":
        data = packets.encode_dl(0, 0, ids, actions=np.zeros(k, np.int64))
    else:
        raise ValueError(f"dl_payload: must be 'logits' or 'actions', got {payload!r}")
    return 8 * len(data)


@lru_cache(maxsize=64)
def ul_bits_table(max_peers: int, hidden_dim: int = 128, content: str = "paper") -> np.ndarray:
    """``table[p]`` = UL bits with ``p`` peers, for p in 0..max_peers (read-only int64 array)."""
    t = np.array([ul_bits(p, hidden_dim, content) for p in range(int(max_peers) + 1)], dtype=np.int64)
    t.setflags(write=False)
    return t


@lru_cache(maxsize=64)
def dl_bits_table(max_peers: int, payload: str = "logits") -> np.ndarray:
    t = np.array([dl_bits(p, payload) for p in range(int(max_peers) + 1)], dtype=np.int64)
    t.setflags(write=False)
    return t
