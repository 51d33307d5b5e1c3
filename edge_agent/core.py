"""What one edge host does in a control step, as pure functions of its inputs.

Batch mode calls these for all agents at once; the edge process calls them for the agents it
hosts. Nothing here knows about the bus or about time.

1. ``local_logits``: the on-board controller on the observations;
2. ``d2d_hidden`` / ``d2d_needed`` / ``ul_packets``: the paper's short-range exchange and the UL.
   A robot with recurrent state hears its FOV peers' h_t over d2d before the UL; the UL packet of
   each agent holding a UL grant carries its own and its FOV peers' h_t (int8 on the air) beside
   positions (the real bytes the bus will carry; the FBL model charges for exactly these).
   Batch mode hears every peer (all agents are rows of one observation); an edge process hears
   the peers hosted elsewhere from their edges' ``d2d`` messages;
3. ``final_logits``: local logits combined with the cloud's DL where it arrived in time;
4. ``select``: masked action selection with uniforms keyed by (seed, step, agent), so the
   result does not depend on how agents are split over processes.

Under ``ul_content="intents"`` the edge pre-samples its local intent before the UL
(``local_intents``: ``select`` on the local logits with the same keyed uniforms, so the intent
is exactly the action it takes when no DL arrives, and drawing it changes no random stream);
the UL then carries the sender's and its FOV peers' positions and intents (3 bits each) and the
sender's own h_t only for a cloud controller that reads it (``ul_hidden_dim``); d2d exchanges
intents instead of hidden states (``d2d_payload``).
"""
from __future__ import annotations

import numpy as np

from services.bus import packets
from services.mapf.controller import (Observation, call_checked, checked_logits, combine, controller_name,
                                     one_hot_logits, select_actions)
from services.mapf.rng import EDGE_SELECT, keyed_uniforms


def selection_uniforms(seed: int, obs: Observation) -> np.ndarray:
    return keyed_uniforms(seed, EDGE_SELECT, obs.t, obs.agent_ids, 1)[:, 0]


def local_logits(controller, obs: Observation) -> np.ndarray:
    """``controller.act(obs)`` checked: ``(obs.n, 5)`` float32 logits, or a one-line
    ``ControllerError`` naming the controller (it raised, or returned a wrong shape or NaN)."""
    def who() -> str:
        return f"edge controller {controller_name(controller)}: act"

    return checked_logits(call_checked(controller.act, obs, who), obs.n, who)


def hidden_dim(controller) -> int:
    """d_h of the recurrent state a controller uploads (0 without one). It sizes the channel's
    scheduling and the cloud's belief, in both modes, from the edge controller actually run."""
    return int(getattr(controller, "hidden_dim", 0) or 0)


def d2d_hidden(controller, obs: Observation) -> np.ndarray | None:
    """h_t of the observed agents in ``obs`` row order, after ``controller.act(obs)``: what their
    UL packets carry and what FOV peers hear over d2d. None for a controller without recurrent
    state (then nothing is exchanged and the UL carries no hidden payload)."""
    rows = getattr(controller, "hidden_of_rows", None)
    if rows is None or not hidden_dim(controller):
        return None
    return np.asarray(rows(obs), np.float32)


def ul_hidden_dim(content: str, hidden_dim: int, cloud_reads_sender_hidden: bool = False) -> int:
    """d_h of the hidden payload a UL of ``content`` carries per row (the channel's scheduling
    size): ``paper`` every agent's h_t, ``intents`` the sender's own only where the cloud reads it
    (the controller-level flag ``reads_sender_hidden``), ``positions`` none."""
    if content == "paper":
        return int(hidden_dim)
    if content == "intents":
        return int(hidden_dim) if cloud_reads_sender_hidden else 0
    return 0


def local_intents(seed: int, obs: Observation, local: np.ndarray, sample: bool) -> np.ndarray:
    """Each row's pre-sampled local intent: the action :func:`select` takes on the local logits
    (same keyed uniforms), i.e. what the robot does when no DL arrives."""
    return select(seed, obs, local, sample)


def d2d_width(content: str, hidden_dim: int) -> int:
    """Columns of the d2d payload per agent: d_h under ``paper`` (0: nothing to exchange), 1 (the
    intent) under ``intents``, 0 under ``positions``."""
    return int(hidden_dim) if content == "paper" else (1 if content == "intents" else 0)


def d2d_payload(content: str, hidden: np.ndarray | None, intents: np.ndarray | None) -> np.ndarray | None:
    """What an edge tells its FOV peers' edges over d2d, per row of ``obs``: h_t under ``paper``
    (None without recurrent state), the intents as an (n, 1) float32 column under ``intents``,
    nothing under ``positions``."""
    if content == "paper":
        return hidden
    if content == "intents" and intents is not None:
        return np.asarray(intents, np.float32).reshape(-1, 1)
    return None


def d2d_needed(obs: Observation, granted: np.ndarray) -> np.ndarray:
    """Ids of the FOV peers of granted rows that are not rows of ``obs`` (hosted elsewhere): the
    agents whose hidden states must be heard over d2d before the UL is sent (sorted, unique)."""
    ks = np.flatnonzero(granted)
    if len(ks) == 0:
        return np.zeros(0, np.int64)
    ptr = obs.peer_ptr
    peers = np.concatenate([obs.peers[ptr[k]:ptr[k + 1]] for k in ks]).astype(np.int64)
    return np.setdiff1d(peers, obs.agent_ids)


def ul_packets(obs: Observation, granted: np.ndarray, hidden: np.ndarray | None, width: int,
               heard: dict[int, np.ndarray] | None = None, content: str = "paper",
               intents: np.ndarray | None = None, sender_hidden: bool = False) -> dict[int, bytes]:
    """UL packet per granted row of ``obs``: sender position, FOV peers' ids and positions and,
    when ``hidden`` (h_t of the rows of ``obs``, (n, d_h)) is given, the hidden states of sender
    and peers. A peer's row comes from ``hidden`` when it is a row of ``obs`` (hosted here; in
    batch mode every agent is), else from ``heard`` (agent id -> h_t heard over d2d); a peer not
    heard gets zeros (a d2d miss, counted by the caller with :func:`d2d_needed`). ``granted`` is a
    bool mask over the rows.

    ``content``: ``paper`` as above; ``positions`` never carries hidden states; ``intents`` carries
    ``intents`` ((n,) pre-sampled actions of the rows) of sender and peers instead (a peer hosted
    elsewhere from ``heard``, id -> its d2d row (1,) of :func:`d2d_payload`; one not heard is
    sent as intent 0 = stay), plus the sender's own h_t when ``sender_hidden``."""
    if content == "intents":
        return _intent_ul_packets(obs, granted, hidden if sender_hidden else None, width, heard, intents)
    if content == "positions":
        hidden = None
    out: dict[int, bytes] = {}
    ks = np.flatnonzero(granted)
    if len(ks) == 0:
        return out
    row_of = None
    if hidden is not None:
        hidden = np.asarray(hidden, np.float32)
        row_of = {int(a): k for k, a in enumerate(obs.agent_ids)}
        zero = np.zeros(hidden.shape[1], np.float32)
    for k in ks:
        a, b = obs.peer_ptr[k], obs.peer_ptr[k + 1]
        peer_ids = obs.peers[a:b]
        peer_pos = obs.peer_pos[a:b] if obs.peer_pos is not None else np.full(len(peer_ids), -1, np.int64)
        h = None
        if hidden is not None:
            rows = [hidden[k]]
            for p in peer_ids.tolist():
                r = row_of.get(p)
                if r is not None:
                    rows.append(hidden[r])
                else:
                    got = heard.get(p) if heard is not None else None
                    rows.append(zero if got is None else got)
            h = np.stack(rows).astype(np.float32, copy=False)
        p = int(obs.positions[k])
        out[int(obs.agent_ids[k])] = packets.encode_ul(obs.t, int(obs.agent_ids[k]), (p // width, p % width),
                                                       peer_ids, np.stack([peer_pos // width, peer_pos % width], 1),
                                                       h)
    return out


def _intent_ul_packets(obs: Observation, granted: np.ndarray, hidden: np.ndarray | None, width: int,
                       heard: dict[int, np.ndarray] | None, intents: np.ndarray | None) -> dict[int, bytes]:
    if intents is None:
        raise ValueError("ul_packets: an intents UL needs the rows' pre-sampled intents")
    intents = np.asarray(intents, np.int64)
    out: dict[int, bytes] = {}
    ks = np.flatnonzero(granted)
    if len(ks) == 0:
        return out
    row_of = {int(a): k for k, a in enumerate(obs.agent_ids)}
    for k in ks:
        a, b = obs.peer_ptr[k], obs.peer_ptr[k + 1]
        peer_ids = obs.peers[a:b]
        peer_pos = obs.peer_pos[a:b] if obs.peer_pos is not None else np.full(len(peer_ids), -1, np.int64)
        it = [int(intents[k])]
        for p in peer_ids.tolist():
            r = row_of.get(p)
            if r is not None:
                it.append(int(intents[r]))
            else:
                got = heard.get(p) if heard is not None else None
                it.append(0 if got is None else int(np.asarray(got).reshape(-1)[0]))
        h = None if hidden is None else np.asarray(hidden, np.float32)[k:k + 1]
        p = int(obs.positions[k])
        out[int(obs.agent_ids[k])] = packets.encode_ul(obs.t, int(obs.agent_ids[k]), (p // width, p % width),
                                                       peer_ids, np.stack([peer_pos // width, peer_pos % width], 1),
                                                       h, np.asarray(it, np.int64))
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
