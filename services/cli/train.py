"""``cdc train local --stage bc|ac``: the local policy's training stages.

Every field of the stage's config dataclass (``services/train/bc_local.py`` ``BCConfig``,
``services/train/ac_local.py`` ``ACConfig``) is a flag (``--dagger-rounds 2``, ``--maps a,b``);
tuples take comma-separated values; ``--init none`` trains from scratch. The run directory
(``--out``) gets ``config.json``, ``log.csv``, ``curve.png``/``.svg``, ``state.pt`` (``--resume``
continues from it) and the exported ``local-gru.npz``.
"""
from __future__ import annotations

import argparse
import dataclasses

STAGES = {"bc": ("services.train.bc_local", "BCConfig"), "ac": ("services.train.ac_local", "ACConfig"),
          "cloud": ("services.train.cloud", "CloudConfig")}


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


def cmd_train(args: argparse.Namespace) -> int:
    pairs = {}
    rest = list(args.overrides)
    quiet = "--quiet" in rest
    rest = [r for r in rest if r != "--quiet"]
    while rest:
        flag = rest.pop(0)
        if not flag.startswith("--"):
            raise ValueError(f"{flag}: expected a --field flag")
        if "=" in flag:
            k, v = flag[2:].split("=", 1)
        else:
            if not rest:
                raise ValueError(f"{flag}: needs a value")
            k, v = flag[2:], rest.pop(0)
        pairs[k.replace("-", "_")] = v
    stage = pairs.pop("stage", None)
    if args.policy == "cloud":
        if stage not in (None, "cloud"):
            raise ValueError(f"--stage: the cloud policy has one stage, got {stage!r}")
        stage = "cloud"
    elif stage not in ("bc", "ac"):
        raise ValueError(f"--stage: must be one of ac, bc, got {stage!r}")
    cfg = build_config(stage, pairs)
    mod, _ = _config_class(stage)
    if getattr(cfg, "init", None):
        from pathlib import Path

        if not Path(cfg.init).is_file():
            raise ValueError(f"--init: checkpoint {cfg.init} not found" +
                             (" (train the bc stage first, or --init none)" if stage != "cloud" else ""))
    mod.train(cfg, progress=not quiet)
    return 0


def register(sub) -> None:
    p = sub.add_parser("train", help="train the learned policies (local: BC, actor-critic; cloud: the residual)",
                       description="cdc train local --stage bc|ac [--FIELD VALUE ...] | cdc train cloud [--FIELD VALUE "
                                   "...]: every field of the stage's config dataclass is a flag (services/train/*.py)")
    p.add_argument("policy", choices=["local", "cloud"])
    p.add_argument("overrides", nargs=argparse.REMAINDER, metavar="--stage bc|ac [--quiet] [--FIELD VALUE ...]",
                   help="the stage, --quiet for no progress bar, and config fields")
    p.set_defaults(func=cmd_train)
