"""A training stage's config from ``--FIELD VALUE`` strings (``cdc train``): every field of the
stage's config dataclass is a flag, read as the type of its default; tuples take comma-separated
values, ``none`` clears an optional path."""
from __future__ import annotations

import dataclasses

STAGES = {"bc": ("services.train.bc_local", "BCConfig"), "ac": ("services.train.ac_local", "ACConfig"),
          "cloud": ("services.train.cloud", "CloudConfig"),
          "plan-resid": ("services.train.plan_resid", "PlanResidConfig")}


def _config_class(stage: str):
    import importlib

    mod, cls = STAGES[stage]
    return importlib.import_module(mod), getattr(importlib.import_module(mod), cls)


def _parse_value(name: str, raw: str, default):
    """A flag's string as the type of the field's default."""
    flag = "--" + name.replace("_", "-")
    try:
        if isinstance(default, bool):
            if raw.lower() not in ("true", "false", "1", "0", "yes", "no"):
                raise ValueError
            return raw.lower() in ("true", "1", "yes")
        if isinstance(default, tuple):
            items = [s for s in raw.split(",") if s]
            if not items:
                raise ValueError
            kind = type(default[0]) if default else str
            return tuple(kind(s) for s in items)
        if default is None or isinstance(default, str):
            return None if raw.lower() == "none" else raw
        return type(default)(raw)
    except ValueError:
        raise ValueError(f"{flag}: cannot read {raw!r} as {type(default).__name__}") from None


def build_config(stage: str, pairs: dict[str, str]):
    _, cls = _config_class(stage)
    base = cls()
    fields = {f.name: f for f in dataclasses.fields(cls)}
    kw = {}
    for k, raw in pairs.items():
        if k not in fields:
            raise ValueError(f"--{k.replace('_', '-')}: not a field of {cls.__name__}")
        kw[k] = _parse_value(k, raw, getattr(base, k))
    cfg = dataclasses.replace(base, **kw)
    for name in ("epochs", "iterations", "batch", "envs", "rollout", "steps", "episodes"):
        if hasattr(cfg, name) and getattr(cfg, name) < 1:
            raise ValueError(f"--{name}: must be >= 1, got {getattr(cfg, name)}")
    for name in ("lr", "gamma", "lam"):
        v = getattr(cfg, name, None)
        if v is not None and not (0 < v <= 1 if name != "lr" else v > 0):
            raise ValueError(f"--{name}: out of range, got {v}")
    return cfg


def run_stage(stage: str, cfg, progress: bool = True) -> None:
    """Train ``stage`` with ``cfg`` (its --init checkpoint must exist)."""
    from pathlib import Path

    mod, _ = _config_class(stage)
    if getattr(cfg, "init", None) and not Path(cfg.init).is_file():
        raise ValueError(f"--init: checkpoint {cfg.init} not found" +
                         (" (train the bc stage first, or --init none)" if stage != "cloud" else ""))
    mod.train(cfg, progress=progress)
