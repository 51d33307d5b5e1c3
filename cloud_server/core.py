"""What the cloud does in a control step, as pure functions of what reached it.

The cloud never sees ground truth. Its picture of the fleet is a :class:`Belief` refreshed only
by delivered UL packets (a sender reports itself and the peers in its FOV); between deliveries
an agent's entry is stale, and ``last_seen`` says how stale. Goals are always known: the cloud
is the warehouse's task manager.
"""
from __future__ import annotations

import numpy as np

from services.bus import packets
from services.mapf.controller import CloudController, CloudView, call_checked, checked_logits, controller_name


class Belief:
    def __init__(self, num_agents: int, d_h: int | None = None):
        self.n = num_agents
        self.positions = np.full(num_agents, -1, np.int64)
        self.last_seen = np.full(num_agents, -1, np.int64)
        self.hidden = None if d_h is None else np.zeros((num_agents, d_h), np.float32)
        # This step's reported pre-sampled local intents (intents ULs), -1 where none arrived: an
        # intent is the action of the step it was drawn for, so it never goes stale into the next.
        self.intents = np.full(num_agents, -1, np.int64)
        # This step's FOV peers of each decodable UL's sender (the DL bundle's rows): kept from the
        # one decode, so the cloud never decodes a packet twice in a step.
        self.peers: dict[int, np.ndarray] = {}

    def update(self, t: int, ul: dict[int, bytes], width: int) -> tuple[np.ndarray, int]:
        """Apply delivered UL packets (agent -> bytes). Returns (reported mask, undecodable count);
        :attr:`peers` then maps each decodable packet's key to its sender's FOV peers.

        Packets apply in key order, a later report of an agent overwriting an earlier one; all
        packets are decoded together (``packets.decode_ul_batch``) and written in one pass,
        each agent taking its last row (:func:`_last_rows`)."""
        reported = np.zeros(self.n, bool)
        self.intents = np.full(self.n, -1, np.int64)
        keys = sorted(ul)
        b = packets.decode_ul_batch([ul[k] for k in keys], 0 if self.hidden is None else self.hidden.shape[1])
        st = b.start
        self.peers = {int(keys[i]): b.ids[st[p] + 1:st[p + 1]] for p, i in enumerate(b.index.tolist())}
        ok = b.ids < self.n  # uint16 on the wire: never negative
        rows = _last_rows(b.ids, ok)
        a = b.ids[rows]
        self.positions[a] = b.pos[rows, 0] * width + b.pos[rows, 1]
        self.last_seen[a] = t
        reported[a] = True
        rows = _last_rows(b.ids, ok & b.has_intents)
        self.intents[b.ids[rows]] = b.intents[rows]
        if self.hidden is not None and len(b.hidden_rows):
            keep = ok[b.hidden_rows]
            h_ids = b.ids[b.hidden_rows[keep]]
            last = _last_rows(h_ids, np.ones(len(h_ids), bool))
            self.hidden[h_ids[last]] = b.hidden[keep][last]
        return reported, b.bad

    def view(self, t: int, goals: np.ndarray, reported: np.ndarray, answer: np.ndarray) -> CloudView:
        return CloudView(t, self.positions.copy(), self.last_seen.copy(), np.asarray(goals, np.int64).copy(),
                         reported, answer, None if self.hidden is None else self.hidden.copy(),
                         self.intents.copy())


def _last_rows(ids: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Row indices, among the rows where ``mask`` holds, of each distinct id's last row."""
    rows = np.flatnonzero(mask)[::-1]
    _, first = np.unique(ids[rows], return_index=True)
    return rows[first]


def dl_packets(t: int, controller: CloudController, view: CloudView, peers_of: dict[int, np.ndarray]) -> dict[int, bytes]:
    """Plan and encode one DL packet per answered agent: its own logits first, then those of the
    peers it reported in its FOV (the paper's DL bundle, ``b0 + b1 |FOV|``); a controller with
    ``dl_peers = False`` sends the receiver's own row only."""
    answer = np.flatnonzero(view.answer)
    if len(answer) == 0:
        return {}
    def who() -> str:
        return f"cloud controller {controller_name(controller)}: plan"

    logits = checked_logits(call_checked(controller.plan, view, who), len(view.answer), who, view.answer)
    # An override travels as actions (8 bit per agent), a residual as quantized logits.
    none = np.zeros(0, np.int64)
    bundle = getattr(controller, "dl_peers", True)
    rows = [np.concatenate([[a], peers_of.get(int(a), none) if bundle else none]).astype(np.int64) for a in answer]
    if controller.mode == "override":
        actions = np.argmax(logits, axis=1)
        return {int(a): packets.encode_dl(t, int(a), ids, actions=actions[ids]) for a, ids in zip(answer, rows)}
    # Logits quantize row by row (one scale per row), so every row a bundle carries is quantized
    # once and sliced into its packets: the same bytes as quantizing each bundle on its own.
    flat = np.concatenate(rows)
    used = np.unique(flat)
    q, s = packets.quantize_logits(logits[used])
    at = np.full(len(view.answer), -1, np.int64)
    at[used] = np.arange(len(used))
    rows_q = at[flat]
    return dict(zip(answer.tolist(), packets.encode_dl_quantized_batch(t, answer, rows, q[rows_q], s[rows_q])))


def dl_batch(t: int, controller: CloudController, view: CloudView,
             peers_of: dict[int, np.ndarray]) -> tuple[dict[int, bytes], np.ndarray | None]:
    """The cloud's answer to one step: the DL packets (:func:`dl_packets`) and, for a controller
    that allocates the DL itself (``allocates``, e.g. ``hybrid``), its (N,) DL scores, by which
    the channel grants the top ``C_DL`` candidates; None lets the channel rank by DL SNR."""
    out = dl_packets(t, controller, view, peers_of)
    if not getattr(controller, "allocates", False) or not out:
        return out, None
    return out, np.asarray(controller.dl_scores(), np.float64)
