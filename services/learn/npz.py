"""The one ``.npz`` convention of the exported networks: every tensor as float32 under its
``state_dict`` name, plus ``__info__``, a JSON string with the format, the config dataclass and
``meta`` (command, seed, wall time, training stage). The edge reads the local network's files
with NumPy alone (``edge_agent/gru_net.py``); these helpers are the torch side."""
from __future__ import annotations

import json
from dataclasses import asdict
from typing import Callable

import numpy as np
import torch
from torch import nn


def save(net: nn.Module, path: str, fmt: str, meta: dict | None = None) -> None:
    arrays = {k: v.detach().cpu().numpy().astype(np.float32) for k, v in net.state_dict().items()}
    info = {"format": fmt, "config": asdict(net.cfg), "meta": meta or {}}
    np.savez_compressed(path, __info__=np.array(json.dumps(info)), **arrays)


def load(path: str, fmt: str, make: Callable[[dict], nn.Module]) -> nn.Module:
    """``make(config dict)`` builds the network; its tensors are then read from the file."""
    with np.load(path, allow_pickle=False) as z:
        info = json.loads(str(z["__info__"]))
        if info.get("format") != fmt:
            raise ValueError(f"{path}: format {info.get('format')!r}, expected {fmt!r}")
        net = make(info["config"])
        missing = [k for k in net.state_dict() if k not in z.files]
        if missing:
            raise ValueError(f"{path}: missing tensors {missing}")
        state = {k: torch.from_numpy(z[k]) for k in net.state_dict()}
    net.load_state_dict(state)
    return net


def info(path: str) -> dict:
    """The ``__info__`` JSON of an exported network (format, config, meta)."""
    with np.load(path, allow_pickle=False) as z:
        return json.loads(str(z["__info__"]))
