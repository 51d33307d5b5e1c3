"""``cdc train local --stage bc|ac``: the local policy's training stages; ``cdc train cloud`` (the
``hybrid`` residual) and ``cdc train plan-resid`` (``hybrid-plan-resid``'s residual on the plan).

Every field of the stage's config dataclass (``services/train/bc_local.py`` ``BCConfig``,
``services/train/ac_local.py`` ``ACConfig``) is a flag (``--dagger-rounds 2``, ``--maps a,b``);
tuples take comma-separated values; ``--init none`` trains from scratch. The run directory
(``--out``) gets ``config.json``, ``log.csv``, ``curve.png``/``.svg``, ``state.pt`` (``--resume``
continues from it) and the exported ``local-gru.npz``.
"""
from __future__ import annotations

import argparse

from services.train.config_flags import build_config, run_stage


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
    if args.policy in ("cloud", "plan-resid"):
        if stage not in (None, args.policy):
            raise ValueError(f"--stage: the {args.policy} policy has one stage, got {stage!r}")
        stage = args.policy
    elif stage not in ("bc", "ac"):
        raise ValueError(f"--stage: must be one of ac, bc, got {stage!r}")
    run_stage(stage, build_config(stage, pairs), progress=not quiet)
    return 0


def register(sub) -> None:
    p = sub.add_parser("train", help="train the learned policies (local: BC, actor-critic; cloud: the residual)",
                       description="cdc train local --stage bc|ac [--FIELD VALUE ...] | cdc train cloud|plan-resid "
                                   "[--FIELD VALUE ...]: every field of the stage's config dataclass is a flag (services/train/*.py)")
    p.add_argument("policy", choices=["local", "cloud", "plan-resid"])
    p.add_argument("overrides", nargs=argparse.REMAINDER, metavar="--stage bc|ac [--quiet] [--FIELD VALUE ...]",
                   help="the stage, --quiet for no progress bar, and config fields")
    p.set_defaults(func=cmd_train)
