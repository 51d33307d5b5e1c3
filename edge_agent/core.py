"""What one edge host does in a control step, as pure functions of its inputs.

Batch mode calls these for all agents at once; the edge process calls them for the agents it
hosts. Nothing here knows about the bus or about time.

1. ``local_logits``: the on-board controller on the observations;
2. ``ul_packets``: the UL packet of each agent holding a UL grant (the real bytes the bus will
   carry; the FBL model charges for exactly these);
3. ``final_logits``: local logits combined with the cloud's DL where it arrived in time;
4. ``select``: masked action selection with uniforms keyed by (seed, step, agent), so the
   result does not depend on how agents are split over processes.
"""
from __future__ import annotations

import numpy as np

from services.bus import packets
from services.mapf.controller import Observation, combine, one_hot_logits, select_actions
from services.mapf.rng import EDGE_SELECT, keyed_uniforms


def selection_uniforms(seed: int, obs: Observation) -> np.ndarray:
    return keyed_uniforms(seed, EDGE_SELECT, obs.t, obs.agent_ids, 1)[:, 0]


def ul_packets(obs: Observation, granted: np.ndarray, hidden: np.ndarray | None, width: int,
               hidden_of: dict[int, np.ndarray] | None = None) -> dict[int, bytes]:
    """UL packet per granted row of ``obs``: sender position, FOV peers' ids and positions, and
    the hidden states of sender and peers (from ``hidden`` for hosted agents and ``hidden_of``
    for peers heard over d2d). ``granted`` is a bool mask over the rows."""
    out: dict[int, bytes] = {}
    for k in np.flatnonzero(granted):
        a, b = obs.peer_ptr[k], obs.peer_ptr[k + 1]
        peer_ids = obs.peers[a:b]
        peer_pos = obs.peer_pos[a:b] if obs.peer_pos is not None else np.full(len(peer_ids), -1, np.int64)
        h = None
        if hidden is not None:
            rows = [hidden[k]]
            for p in peer_ids:
                rows.append(hidden_of[int(p)] if hidden_of is not None and int(p) in hidden_of
                            else np.zeros_like(hidden[k]))
            h = np.stack(rows).astype(np.float32)
        p = int(obs.positions[k])
        out[int(obs.agent_ids[k])] = packets.encode_ul(obs.t, int(obs.agent_ids[k]), (p // width, p % width),
                                                       peer_ids, np.stack([peer_pos // width, peer_pos % width], 1),
                                                       h)
    return out


def dl_logits(obs: Observation, dl: dict[int, bytes], mode: str) -> tuple[np.ndarray, np.ndarray]:
    """Decode the DL packets addressed to hosted agents -> (cloud logits (n,5), delivered mask (n,)).
    A packet that fails to decode is treated as not delivered (and counted by the caller)."""
    n = obs.n
    cloud = np.zeros((n, 5), np.float32)
    delivered = np.zeros(n, bool)
    row_of = {int(a): k for k, a in enumerate(obs.agent_ids)}
    for agent, data in dl.items():
        k = row_of.get(int(agent))
        if k is None:
            continue
        try:
            msg = packets.decode_dl(data)
        except packets.WireError:
            continue
        ids = msg.agent_ids.tolist()
        if msg.receiver_id != int(agent) or int(agent) not in ids:
            continue
        j = ids.index(int(agent))
        cloud[k] = msg.logits[j] if msg.logits is not None else one_hot_logits(msg.actions[j:j + 1])[0]
        delivered[k] = True
    return cloud, delivered


def final_logits(local: np.ndarray, cloud: np.ndarray, delivered: np.ndarray, mode: str) -> np.ndarray:
    return combine(local, cloud, delivered, mode)


def select(seed: int, obs: Observation, logits: np.ndarray, sample: bool) -> np.ndarray:
    return select_actions(logits, obs.mask, sample, selection_uniforms(seed, obs) if sample else None)
