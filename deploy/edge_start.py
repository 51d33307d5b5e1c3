"""An edge controller's start-up: its imports, its reset on a map, and the process's peak RSS.

    python -m deploy.edge_start [--controller local-follow] [--map gen:random:64x64:0.2:seed=1] [--agents 4]

The part of an edge process's start that its controller owns (issue 23: "starts in <= 2 s and stays
<= 60 MB RSS"): the edge's imports (``edge_agent.controllers``: every shipped edge controller and
the ground floor), building the controller (its weights) and ``reset`` on the map for ``--agents``
hosted robots (``astar-follow``'s static table and distance fields are built here, once per map per
process). Wall seconds from before the imports; peak RSS of this process
(``resource.getrusage``), interpreter included. The bus session is not opened: its cost is the same
for every controller (``cdc bench service`` reports edge RSS of real runs). Prints one line, and
exits 1 if torch was imported (an edge never imports it).
"""
from __future__ import annotations

import time

T0 = time.perf_counter()  # before the edge's imports

import argparse  # noqa: E402
import resource  # noqa: E402
import sys  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m deploy.edge_start", description=__doc__.splitlines()[0])
    ap.add_argument("--controller", default="local-follow")
    ap.add_argument("--map", default="gen:random:64x64:0.2:seed=1")
    ap.add_argument("--agents", type=int, default=4)
    args = ap.parse_args(argv)
    import numpy as np

    from edge_agent.controllers import resolve
    from services.mapf.fields import FieldCache
    from services.mapf.maps import resolve_map

    t_imports = time.perf_counter() - T0
    try:  # the edge's own lookup: a shipped name or a plugin's module:Class
        cls = resolve(args.controller)
    except (ValueError, ImportError) as e:
        msg = str(e).splitlines()[0].removeprefix("--local: ")
        print(f"edge_start: error: --controller: {msg}", file=sys.stderr)
        return 2
    if args.agents < 1:
        print(f"edge_start: error: --agents: must be a positive integer, got {args.agents}", file=sys.stderr)
        return 2
    try:
        grid = resolve_map(args.map)
    except ValueError as e:
        print(f"edge_start: error: --map: {str(e).splitlines()[0]}", file=sys.stderr)
        return 2
    t1 = time.perf_counter()
    ctl = cls()
    ctl.reset(grid, np.arange(min(args.agents, len(grid.free_cells))), FieldCache(grid), 0)
    t_reset = time.perf_counter() - t1
    rss_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    torch = "torch" in sys.modules
    print(f"{args.controller} on {args.map}, {args.agents} agents: imports {t_imports:.2f} s, "
          f"build + reset {t_reset:.2f} s, start {time.perf_counter() - T0:.2f} s; peak RSS {rss_mb:.1f} MB; "
          f"torch imported: {'yes' if torch else 'no'}")
    return 1 if torch else 0


if __name__ == "__main__":
    raise SystemExit(main())
