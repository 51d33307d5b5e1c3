"""The cloud's encoders and heads (the paper's "Fused context and encoders" (iii) and "Heads and selector").

One torch module, :class:`CloudNet`, batched over agents. Its inputs are what
``cloud_server.context.ContextBuilder.build`` returns per answered agent: the fused crop ``x``
(B, C, k, k) — channels ``obstacle, heuristic, per, others_0..H, self_1..H`` (C = 10 for H = 3,
k = 7) — and the mirrored local logits ``logits`` (B, 5) (unmasked). This module lives on the
ground floor (``services.learn``), so it reads channel *names* (:meth:`CloudNetConfig.for_channels`)
rather than importing the context builder. The network::

    Enc-1 (actor):  x (C,k,k) -> conv 3x3 (c1, pad 1) -> ReLU -> conv 3x3 (c2) -> ReLU -> conv 3x3 (c3) -> ReLU
                    -> flatten (c3 (k-4)^2) ++ centred logits (5) -> linear fc -> ReLU = h_pre
        h_pre -> actor residual head: linear head -> ReLU -> linear 5 (zero init) = Δℓ
        h_pre -> value head: linear 1 = V_ψ (the cloud critic)
    Enc-2 (relief): x[belief channels] -> the same trunk shape (its own widths) ++ centred logits (5) -> h_gru
        h_gru -> relief head: linear 4 -> sigmoid = σ (vertex, edge, wall, wait)
    Enc-3 (EEM):    x (all C channels) -> its own small trunk -> h_eve
        h_eve -> risk head: linear 4 -> sigmoid = ρ (vertex, edge, wall, wait)

Decisions:

- **How the logits enter Enc-1 and Enc-2.** Concatenated once, after the conv trunk, to the
  flattened features before the encoder's fully connected layer (not broadcast as 5 constant
  image planes: that would cost 5 k² extra inputs to the first conv for the same information).
  They enter *centred*, ``ℓ − mean(ℓ)`` over the 5 actions: a softmax is invariant to a constant
  shift, so only differences carry information, and centring removes the arbitrary offset of the
  mirror's head. They are unmasked (as the mirror gives them); legality is readable from the
  ``obstacle`` channel at the centre's four neighbours, and masking happens at selection. They
  are constants for this network (detached: the mirror is frozen).
- **Which channels each encoder reads.** Enc-1 and Enc-3 read the whole fused crop (heuristic,
  PER, belief and the obstacle channel, the paper's "optional occupancy channel"); Enc-2 reads the
  belief channels only (``others_*``, ``self_*``: :attr:`CloudNetConfig.relief_channels`) plus the
  GRU logits, as the paper names it. Three separate trunks, no shared weights: the relief and risk
  losses never move the actor's encoder, and the actor's policy gradient never moves the EEM.
- **Δℓ = 0 at initialisation, exactly.** The residual head's last layer has zero weight and zero
  bias, so ``Δℓ`` is exactly 0.0 for any input and ``ℓ_cloud = ℓ_local + Δℓ`` equals ``ℓ_local``
  bit for bit: an untrained cloud reproduces ``local-gru``'s actions. The gradient of the last
  layer's weight is ``h_headᵀ ∂L/∂Δℓ`` (non-zero), so the first optimiser step moves it.
- **σ and ρ are sigmoids** (in (0, 1), as eq. 7 and the DL score need). ρ is trained with the
  class-balanced BCE of eq. 6 on its logits (:func:`balanced_bce`, the torch twin of
  ``cloud_server.events.balanced_bce``; equal to it, tested); σ is fit by squared error to the
  counterfactual Δy = y⁽⁰⁾ − y⁽¹⁾ (the paper's L_P), which can be negative: a sigmoid cannot go
  below 0, so "the cloud makes it worse" is learned as σ → 0, which is what the scheduler needs.
  :class:`CloudOut` carries the pre-sigmoid logits too (``risk_logits``, ``relief_logits``).
- **Size** (defaults, C = 10, k = 7): 89,302 parameters, 493,160 multiply-adds per agent
  (:func:`count`; Enc-1 306k of them). The widths were chosen by time: the 3x3 convs are ~80 % of the
  forward (oneDNN), and the forward for 256 agents on one thread is ~5-6.5 ms (``docs/cloud_policy.md``).

:func:`export_npz` / :func:`load_npz` use the local network's ``.npz`` convention: every tensor
float32 under its ``state_dict`` name plus ``__info__``, a JSON string with ``format``
(``"cdc-cloud-net/1"``), ``config`` and ``meta``.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import NamedTuple, Sequence

import torch
from torch import nn

from . import npz
from .local_net import frozen_convs

N_ACTIONS = 5
N_EVENTS = 4  # vertex, edge, wall, wait (cloud_server.events.EVENTS)
FORMAT = "cdc-cloud-net/1"


def _belief_indices(names: Sequence[str]) -> tuple[int, ...]:
    return tuple(i for i, n in enumerate(names) if n.startswith("others_") or n.startswith("self_"))


# the ContextBuilder layout for k = 7, H = 3: obstacle, heuristic, per, others_0..3, self_1..3
_DEFAULT_NAMES = ("obstacle", "heuristic", "per", "others_0", "others_1", "others_2", "others_3",
                  "self_1", "self_2", "self_3")


@dataclass(frozen=True)
class CloudNetConfig:
    in_channels: int = len(_DEFAULT_NAMES)  # C of the fused crop (ContextBuilder.channels)
    crop: int = 7  # k (odd, >= 5: two unpadded 3x3 convs)
    relief_channels: tuple[int, ...] = field(default=_belief_indices(_DEFAULT_NAMES))  # Enc-2's input channels
    enc1: tuple[int, int, int] = (16, 32, 32)  # conv widths c1, c2, c3 (the local network's trunk)
    enc1_fc: int = 128  # h_pre
    head: int = 64  # hidden width of the actor residual head
    enc2: tuple[int, int, int] = (8, 16, 16)
    enc2_fc: int = 64  # h_gru
    enc3: tuple[int, int, int] = (8, 16, 16)
    enc3_fc: int = 64  # h_eve

    def __post_init__(self):  # JSON gives lists: keep the frozen config hashable and comparable
        for name in ("relief_channels", "enc1", "enc2", "enc3"):
            object.__setattr__(self, name, tuple(int(v) for v in getattr(self, name)))

    @classmethod
    def for_channels(cls, names: Sequence[str], crop: int = 7, **kw) -> "CloudNetConfig":
        """A config for a context with these channel names (``ContextBuilder.channels``): C =
        ``len(names)``, Enc-2 on the ``others_*`` and ``self_*`` channels."""
        return cls(in_channels=len(names), crop=crop, relief_channels=_belief_indices(names), **kw).validate()

    def validate(self) -> "CloudNetConfig":
        if self.in_channels < 1:
            raise ValueError(f"in_channels: must be >= 1, got {self.in_channels}")
        if self.crop < 5 or self.crop % 2 == 0:
            raise ValueError(f"crop: must be odd and >= 5, got {self.crop}")
        rc = self.relief_channels
        if not rc or len(set(rc)) != len(rc) or min(rc) < 0 or max(rc) >= self.in_channels:
            raise ValueError(f"relief_channels: distinct indices in [0, {self.in_channels}), got {rc}")
        for name in ("enc1", "enc2", "enc3"):
            w = getattr(self, name)
            if len(w) != 3 or min(w) < 1:
                raise ValueError(f"{name}: three positive conv widths, got {w}")
        if min(self.enc1_fc, self.head, self.enc2_fc, self.enc3_fc) < 1:
            raise ValueError("fc widths must be positive")
        return self


class CloudOut(NamedTuple):
    delta: torch.Tensor  # (B, 5) Δℓ; ℓ_cloud = ℓ_local + Δℓ
    value: torch.Tensor  # (B,) V_ψ
    relief: torch.Tensor  # (B, 4) σ in (0, 1)
    risk: torch.Tensor  # (B, 4) ρ in (0, 1)
    relief_logits: torch.Tensor  # (B, 4) pre-sigmoid σ
    risk_logits: torch.Tensor  # (B, 4) pre-sigmoid ρ (BCE with logits)


class Encoder(nn.Module):
    """conv 3x3 (pad 1) -> conv 3x3 -> conv 3x3, ReLU each, flatten, ++ ``extra`` inputs, linear, ReLU."""

    def __init__(self, in_ch: int, crop: int, widths: tuple[int, int, int], fc: int, extra: int):
        super().__init__()
        c1, c2, c3 = widths
        self.conv1 = nn.Conv2d(in_ch, c1, 3, padding=1)
        self.conv2 = nn.Conv2d(c1, c2, 3)
        self.conv3 = nn.Conv2d(c2, c3, 3)
        self.fc = nn.Linear(c3 * (crop - 4) ** 2 + extra, fc)

    def forward(self, x: torch.Tensor, extra: torch.Tensor | None = None, convs=None) -> torch.Tensor:
        """``convs``: a callable standing in for the three ReLU convolutions (``local_net.frozen_convs``)."""
        if convs is None:
            x = torch.relu(self.conv1(x))
            x = torch.relu(self.conv2(x))
            x = torch.relu(self.conv3(x)).flatten(1)
        else:
            x = convs(x).flatten(1)
        if extra is not None:
            x = torch.cat([x, extra], dim=1)
        return torch.relu(self.fc(x))

    def macs(self, in_ch: int, crop: int, extra: int) -> int:
        c1, c2, c3 = self.conv1.out_channels, self.conv2.out_channels, self.conv3.out_channels
        k = crop
        m = k * k * c1 * in_ch * 9 + (k - 2) ** 2 * c2 * c1 * 9 + (k - 4) ** 2 * c3 * c2 * 9
        return m + (c3 * (k - 4) ** 2 + extra) * self.fc.out_features


class CloudNet(nn.Module):
    """Enc-1 → actor residual Δℓ and value; Enc-2 → relief σ; Enc-3 → risk ρ (module doc)."""

    def __init__(self, cfg: CloudNetConfig = CloudNetConfig()):
        super().__init__()
        self.cfg = cfg.validate()
        c, k = cfg.in_channels, cfg.crop
        self.enc1 = Encoder(c, k, cfg.enc1, cfg.enc1_fc, N_ACTIONS)
        self.actor1 = nn.Linear(cfg.enc1_fc, cfg.head)
        self.actor2 = nn.Linear(cfg.head, N_ACTIONS)
        self.value_head = nn.Linear(cfg.enc1_fc, 1)
        self.enc2 = Encoder(len(cfg.relief_channels), k, cfg.enc2, cfg.enc2_fc, N_ACTIONS)
        self.relief_head = nn.Linear(cfg.enc2_fc, N_EVENTS)
        self.enc3 = Encoder(c, k, cfg.enc3, cfg.enc3_fc, 0)
        self.risk_head = nn.Linear(cfg.enc3_fc, N_EVENTS)
        nn.init.zeros_(self.actor2.weight)  # Δℓ ≡ 0 at init: exact fallback to the local policy
        nn.init.zeros_(self.actor2.bias)
        rc = cfg.relief_channels
        # a contiguous run of channels is a view (no copy); otherwise an index gather
        self._relief_slice = slice(rc[0], rc[-1] + 1) if rc == tuple(range(rc[0], rc[-1] + 1)) else None
        self.register_buffer("_relief_idx", torch.tensor(rc, dtype=torch.long), persistent=False)

    def _check(self, x: torch.Tensor, logits: torch.Tensor) -> None:
        c, k = self.cfg.in_channels, self.cfg.crop
        if x.dim() != 4 or tuple(x.shape[1:]) != (c, k, k):
            raise ValueError(f"x: expected (B, {c}, {k}, {k}), got {tuple(x.shape)}")
        if tuple(logits.shape) != (x.shape[0], N_ACTIONS):
            raise ValueError(f"logits: expected ({x.shape[0]}, {N_ACTIONS}), got {tuple(logits.shape)}")

    def frozen_convs(self) -> tuple:
        """Inference-only conv stacks of Enc-1, Enc-2, Enc-3 for :meth:`forward`'s ``convs``
        (``local_net.frozen_convs``: the same bits, ~2x faster at a cloud's batch sizes; they
        keep the weights as they are now, so only for a network that no longer trains)."""
        k = self.cfg.crop
        return tuple(frozen_convs((e.conv1, e.conv2, e.conv3), e.conv1.in_channels, k)
                     for e in (self.enc1, self.enc2, self.enc3))

    def forward(self, x: torch.Tensor, logits: torch.Tensor, convs: tuple | None = None) -> CloudOut:
        """``x`` (B, C, k, k) fused crops, ``logits`` (B, 5) mirrored local logits (unmasked).
        ``convs``: :meth:`frozen_convs` (inference)."""
        c1, c2, c3 = convs if convs is not None else (None, None, None)
        self._check(x, logits)
        lc = logits.detach()
        lc = lc - lc.mean(dim=1, keepdim=True)
        h_pre = self.enc1(x, lc, c1)
        delta = self.actor2(torch.relu(self.actor1(h_pre)))
        value = self.value_head(h_pre).squeeze(-1)
        xb = x[:, self._relief_slice] if self._relief_slice is not None else x.index_select(1, self._relief_idx)
        z_rel = self.relief_head(self.enc2(xb, lc, c2))
        z_risk = self.risk_head(self.enc3(x, None, c3))
        return CloudOut(delta, value, torch.sigmoid(z_rel), torch.sigmoid(z_risk), z_rel, z_risk)


def cloud_logits(local: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """ℓ_cloud = ℓ_local + Δℓ (unmasked; mask at selection as the edge does)."""
    return local + delta


def balanced_bce(z: torch.Tensor, y: torch.Tensor, pos_weight, alpha) -> torch.Tensor:
    """Eq. (6) in torch: mean over samples of ``Σ_e α_e BCE_pw(σ(z_e), y_e)`` for risk logits ``z``
    (B, 4); ``pos_weight``, ``alpha`` (4,) from ``cloud_server.events.class_weights``. Equal to
    ``cloud_server.events.balanced_bce`` (tested)."""
    pw = torch.as_tensor(pos_weight, dtype=z.dtype, device=z.device)
    a = torch.as_tensor(alpha, dtype=z.dtype, device=z.device)
    y = torch.as_tensor(y, dtype=z.dtype, device=z.device)
    per = -(pw * y * nn.functional.logsigmoid(z) + (1.0 - y) * nn.functional.logsigmoid(-z))
    return (per * a).sum(dim=1).mean()


def count(net: CloudNet) -> tuple[int, int]:
    """(parameters, multiply-adds per agent) of one forward."""
    c = net.cfg
    params = sum(p.numel() for p in net.parameters())
    macs = net.enc1.macs(c.in_channels, c.crop, N_ACTIONS)
    macs += c.enc1_fc * c.head + c.head * N_ACTIONS + c.enc1_fc
    macs += net.enc2.macs(len(c.relief_channels), c.crop, N_ACTIONS) + c.enc2_fc * N_EVENTS
    macs += net.enc3.macs(c.in_channels, c.crop, 0) + c.enc3_fc * N_EVENTS
    return params, macs


def export_npz(net: CloudNet, path: str, meta: dict | None = None) -> None:
    """Every weight as float32 under its ``state_dict`` name, plus the config and ``meta`` (command,
    seed, wall time, training stage) as a JSON string ``__info__`` (``services/learn/npz.py``)."""
    npz.save(net, path, FORMAT, meta)


def load_npz(path: str) -> CloudNet:
    """A :class:`CloudNet` from an exported ``.npz`` (the inverse of :func:`export_npz`)."""
    return npz.load(path, FORMAT, lambda cfg: CloudNet(CloudNetConfig(**cfg)))


def load_info(path: str) -> dict:
    """The ``__info__`` JSON of an exported network (format, config, meta)."""
    return npz.info(path)


__all__ = ["FORMAT", "N_ACTIONS", "N_EVENTS", "CloudNetConfig", "CloudNet", "CloudOut", "Encoder", "cloud_logits",
           "balanced_bce", "count", "export_npz", "load_npz", "load_info"]
