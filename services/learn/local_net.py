"""The on-board CNN-GRU policy of the paper's "Local Policy" section, in torch.

Inputs per agent (``services.mapf.controller.Observation``): the 3x7x7 FOV (obstacles, agents,
guide), the relative goal vector and the normalised coordinates. The network::

    fov (3,7,7) -> conv 3x3 (16, pad 1) -> ReLU -> conv 3x3 (32) -> ReLU -> conv 3x3 (32) -> ReLU
                -> flatten (32*3*3) ++ goal_vec (2) ++ coords (2) -> linear 128 -> ReLU
                -> GRUCell(128, d_h = 128) -> h_t
    h_t -> policy head (5 logits, illegal actions masked before the softmax: eq. 3)
    h_t -> value head (1)

:func:`export_npz` writes every tensor under the names ``edge_agent.gru_net`` reads; the NumPy
forward pass there must equal :meth:`LocalNet.step` to 1e-5 (tested).
"""
from __future__ import annotations

import warnings
from dataclasses import dataclass

import torch
from torch import nn

from . import npz

N_ACTIONS = 5
FORMAT = "cdc-local-gru/1"


@dataclass(frozen=True)
class NetConfig:
    fov: int = 7
    c1: int = 16
    c2: int = 32
    c3: int = 32
    fc: int = 128
    d_h: int = 128
    recurrent: bool = True  # False: the feed-forward ablation (the GRU replaced by a linear+tanh layer)
    in_ch: int = 3  # FOV channels: obstacles, agents, guide (+ the on-board plan: local-follow's 4)


def frozen_convs(convs, in_channels: int, size: int):
    """An inference-only stand-in for ``relu(conv(..relu(conv(x))))`` through ``convs`` in order:
    traced, frozen and optimized by ``torch.jit`` (oneDNN convolutions with prepacked weights,
    the activations kept in oneDNN's blocked layout from layer to layer, the ReLUs in place).

    Why: measured on this host for the mirror's three layers at 200-256 agents, 1.3-1.6 ms
    against 3.2-3.8 ms eager; from two samples up the result is the eager layers' bits (tested
    in ``tests/test_cloud_context.py``). A single sample takes another oneDNN kernel eagerly
    (other bits), so a batch of one goes through the eager layers. The copy holds the weights
    as they are now: for a network that no longer trains (the cloud loads it from a file).
    ``torch.jit.trace`` is deprecated in torch 2.13 (its warning is silenced here); where
    tracing fails the eager layers run (the same bits, the old speed)."""
    layers = []
    for c in convs:
        layers += [c, nn.ReLU()]
    seq = nn.Sequential(*layers).eval()
    try:
        with torch.no_grad(), warnings.catch_warnings():
            warnings.simplefilter("ignore", DeprecationWarning)
            frozen = torch.jit.optimize_for_inference(torch.jit.freeze(torch.jit.trace(
                seq, torch.zeros(2, in_channels, size, size))))
    except (AttributeError, RuntimeError):
        return seq

    def run(x: torch.Tensor) -> torch.Tensor:
        return frozen(x) if x.shape[0] > 1 else seq(x)
    return run


class LocalNet(nn.Module):
    def __init__(self, cfg: NetConfig = NetConfig()):
        super().__init__()
        self.cfg = cfg
        f = cfg.fov
        if f < 5:
            raise ValueError(f"fov: the network needs a FOV of at least 5, got {f}")
        self.conv1 = nn.Conv2d(cfg.in_ch, cfg.c1, 3, padding=1)
        self.conv2 = nn.Conv2d(cfg.c1, cfg.c2, 3)
        self.conv3 = nn.Conv2d(cfg.c2, cfg.c3, 3)
        flat = cfg.c3 * (f - 4) * (f - 4)
        self.fc = nn.Linear(flat + 4, cfg.fc)
        if cfg.recurrent:
            self.gru = nn.GRUCell(cfg.fc, cfg.d_h)
        else:
            self.ff = nn.Linear(cfg.fc, cfg.d_h)
        self.pi = nn.Linear(cfg.d_h, N_ACTIONS)
        self.v = nn.Linear(cfg.d_h, 1)

    def encode(self, fov: torch.Tensor, goal_vec: torch.Tensor, coords: torch.Tensor, convs=None) -> torch.Tensor:
        """``convs``: a callable standing in for the three ReLU convolutions (``frozen_convs``)."""
        if convs is None:
            x = torch.relu(self.conv1(fov))
            x = torch.relu(self.conv2(x))
            x = torch.relu(self.conv3(x))
        else:
            x = convs(fov)
        x = torch.cat([x.flatten(1), goal_vec, coords], dim=1)
        return torch.relu(self.fc(x))

    def core(self, x: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        if self.cfg.recurrent:
            return self.gru(x, h)
        return torch.tanh(self.ff(x))

    def step(self, fov, goal_vec, coords, h, convs=None):
        """One step for a batch of agents -> (logits (B,5), value (B,), h_t (B,d_h)). Unmasked.
        ``convs``: see :meth:`encode`."""
        h = self.core(self.encode(fov, goal_vec, coords, convs), h)
        return self.pi(h), self.v(h).squeeze(-1), h

    def unroll(self, fov, goal_vec, coords, h0, starts=None):
        """A (T, B, ...) sequence from h0 (B, d_h). ``starts`` (T, B) bool resets h to zero before
        the step where a robot restarts. -> logits (T,B,5), values (T,B), h_T."""
        t_len, b = fov.shape[:2]
        x = self.encode(fov.flatten(0, 1), goal_vec.flatten(0, 1), coords.flatten(0, 1)).view(t_len, b, -1)
        h = h0
        hs = []
        for t in range(t_len):
            if starts is not None:
                h = h * (~starts[t]).unsqueeze(-1).to(h.dtype)
            h = self.core(x[t], h)
            hs.append(h)
        hs = torch.stack(hs)
        return self.pi(hs), self.v(hs).squeeze(-1), h

    def zero_state(self, b: int) -> torch.Tensor:
        return torch.zeros(b, self.cfg.d_h)


def masked_logits(logits: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    """Illegal actions at -inf before the softmax (the paper's eq. 3); stay is always legal."""
    return logits.masked_fill(~mask, float("-inf"))


def count(net: LocalNet) -> tuple[int, int]:
    """(parameters, multiply-adds per agent-step)."""
    c = net.cfg
    f = c.fov
    params = sum(p.numel() for p in net.parameters())
    macs = f * f * c.c1 * c.in_ch * 9 + (f - 2) ** 2 * c.c2 * c.c1 * 9 + (f - 4) ** 2 * c.c3 * c.c2 * 9
    macs += (c.c3 * (f - 4) ** 2 + 4) * c.fc
    macs += (3 * c.fc * c.d_h + 3 * c.d_h * c.d_h) if c.recurrent else c.fc * c.d_h
    macs += c.d_h * (N_ACTIONS + 1)
    return params, macs


def export_npz(net: LocalNet, path: str, meta: dict | None = None) -> None:
    """Every weight as float32 under a fixed name, plus the config and ``meta`` (command, seed,
    wall time, training stage) as a JSON string (``services/learn/npz.py``)."""
    npz.save(net, path, FORMAT, meta)


def load_npz(path: str) -> LocalNet:
    """A torch network from an exported ``.npz`` (the inverse of :func:`export_npz`)."""
    return npz.load(path, FORMAT, lambda cfg: LocalNet(NetConfig(**cfg)))
