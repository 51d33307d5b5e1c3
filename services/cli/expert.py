"""``cdc expert``: record expert demonstrations for behaviour cloning
(:mod:`services.train.demonstrations`: the experts, the episodes and the ``.npz`` layout).

    cdc expert --controller odrm|pibt --map MAP --agents N --episodes E --out data.npz
"""
from __future__ import annotations

import argparse

from services.train.demonstrations import EXPERTS, record, save


def cmd_expert(args: argparse.Namespace) -> int:
    if args.agents <= 0:
        raise ValueError(f"--agents: must be a positive integer, got {args.agents}")
    if args.steps < 1:
        raise ValueError(f"--steps: must be >= 1, got {args.steps}")
    if args.tau_ms <= 0:
        raise ValueError(f"--tau-ms: must be positive, got {args.tau_ms}")
    data = record(args.controller, args.map, args.agents, args.episodes, args.steps, args.seed, args.fov,
                  (args.eps_stay, args.eps_side, args.eps_back), args.tau_ms, args.maps_dir, args.scen,
                  progress=not args.quiet)
    save(args.out, data)
    t = data["tnct"]
    print(f"wrote {args.out}: {len(data['action'])} samples ({args.episodes} episodes x {args.steps} steps x "
          f"{args.agents} agents), expert TNCT mean {t.mean():.1f}")
    return 0


def register(sub) -> None:
    from services.runner.config import DEFAULT_MAP, RunConfig

    d = RunConfig()
    p = sub.add_parser("expert", help="record expert demonstrations (observation, mask, action) for behaviour cloning")
    p.add_argument("--controller", required=True, choices=sorted(EXPERTS), help="the expert: odrm or pibt")
    p.add_argument("--map", default=DEFAULT_MAP, help="path, MovingAI name, or gen:KIND:HxW:... spec")
    p.add_argument("--maps-dir", default=None)
    p.add_argument("--scen", default=None, help="MovingAI .scen task list")
    p.add_argument("--agents", type=int, default=d.agents)
    p.add_argument("--episodes", type=int, default=1)
    p.add_argument("--steps", type=int, default=d.steps, help="horizon H per episode")
    p.add_argument("--seed", type=int, default=d.seed, help="episode e uses seed + e")
    p.add_argument("--fov", type=int, default=d.fov)
    p.add_argument("--eps-stay", type=float, default=d.eps_stay)
    p.add_argument("--eps-side", type=float, default=d.eps_side)
    p.add_argument("--eps-back", type=float, default=d.eps_back)
    p.add_argument("--tau-ms", type=float, default=d.tau_ms, help="ODrM* wall-clock budget per step")
    p.add_argument("--out", required=True, metavar="PATH.npz")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=cmd_expert)
