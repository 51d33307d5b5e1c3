"""``odrm-astar``: the paper's communication-aware centralized baseline, eq. (14).

    a_i(t) = A*(s_i(t))                   if agent i had no successful UL-DL exchange at t,
    a_i(t) = ODrM*_{local,tau}(s_V(t))_i   if it had one and lies in V^t.

The agents without an exchange are the edge's business (they run ``local-astar``); this cloud
controller answers the connected ones. Every step it

1. predicts every agent it knows about (believed positions, known goals) one shortest-path move
   ahead, the rule local A* follows (``services.mapf.conflicts.shortest_moves``);
2. detects the conflicts of those predicted moves (vertex, swap, move into a staying agent; with
   ``lookahead > 1`` also along the rolled-out shortest paths);
3. collects V^t, the connected agents inside a ``window x window`` (9 x 9) square around any
   detected conflict, and plans them jointly with ODrM* (``services.mapf.odrm``) from their
   current states, anytime within the budget ``tau``; the agents it does not plan are moving
   obstacles at their predicted next cells;
4. answers every connected agent: V^t gets its ODrM* move, the rest their A* move (eq. 14: the
   centralized action replaces the A* move only inside V^t). If ODrM* found no step within
   ``tau`` (status "timeout") V^t keeps its A* moves; a "partial" plan is used as is.

The budget ``tau`` is by default a count of ODrM* expansions per step (``budget="expansions"``,
``expansions``): the plan, and so the run's TNCT, is then the same on any machine under any load.
``budget="wall"`` makes it the paper's wall-clock budget ``tau_ms`` per ``plan`` call instead
(what a real-time cloud has; the plan then depends on the machine and its load).

ODrM* runs with a finite horizon (``horizon`` steps: conflicts are resolved inside the window,
the exact cost-to-go of the individual shortest paths is charged beyond it), the lifelong
"windowed" objective; the paper's window is spatial (9 x 9), ours is also temporal.

Per step :meth:`step_report` says whether ODrM* ran, the number of conflict windows, |V^t|,
the status and time of the solve; :meth:`summary` aggregates them over the run.
"""
from __future__ import annotations

import time
from collections import OrderedDict

import numpy as np

from services.mapf.conflicts import believed_unique, in_windows, predicted_conflicts, shortest_moves
from services.mapf.controller import CloudView, one_hot_logits
from services.mapf.grid import Grid
from services.mapf.heuristics import DistanceCache
from services.mapf import odrm

BUDGETS = ("expansions", "wall")  # what bounds one plan call's search: an expansion count, or wall-clock tau_ms
# The default expansion budget per plan call: the count the paper's 20 ms wall-clock budget reaches on
# an unloaded run of the development machine (2 cores, shared). Measured with --odrm-budget wall
# --tau-ms 20 on maze-32-32-4 and random-32-32-20, N = 128, r_ch = 1, FBL channel, topk-snr, 128 steps,
# seeds 0-4, twice, under nice -n -5 beside the machine's background load: for each ODrM* solve that
# hit the deadline (880 of them), expansions x wall time / the thread's CPU time (the count that
# search window gives with the CPU to itself); the median, 2,601 (quartiles 1,724 and 3,334), rounded.
# docs/planners.md "The budget" says the same.
DEFAULT_EXPANSIONS = 2600


def check_budget(budget, expansions) -> None:
    """A one-line ValueError naming the field for an unknown budget kind or a count that is not a
    positive integer."""
    if budget not in BUDGETS:
        raise ValueError(f"odrm_budget: must be one of {', '.join(BUDGETS)}, got {budget!r}")
    if isinstance(expansions, bool) or not isinstance(expansions, (int, np.integer)) or expansions < 1:
        raise ValueError(f"odrm_expansions: must be a positive integer, got {expansions!r}")


class OdrmAStar:
    name = "odrm-astar"
    mode = "override"

    def __init__(self, tau_ms: float = 20.0, window: int = 9, horizon: int = 4, epsilon: float = 10.0,
                 lookahead: int = 1, deepening: bool = True, budget: str = "expansions",
                 expansions: int = DEFAULT_EXPANSIONS, **_):
        if tau_ms <= 0:
            raise ValueError(f"tau_ms: must be positive, got {tau_ms}")
        if window < 1 or window % 2 == 0:
            raise ValueError(f"window: must be a positive odd integer, got {window}")
        check_budget(budget, expansions)
        self.budget = budget
        self.expansions = int(expansions)
        self.tau_s = float(tau_ms) / 1e3
        self.window = int(window)
        self.horizon = int(horizon)
        self.epsilon = float(epsilon)
        self.lookahead = int(lookahead)
        self.deepening = bool(deepening)

    def configure(self, run) -> None:
        """The run's budget (RunConfig ``odrm_budget``, ``odrm_expansions``; ``tau_ms`` comes with the
        constructor)."""
        check_budget(run.odrm_budget, run.odrm_expansions)
        self.budget = run.odrm_budget
        self.expansions = int(run.odrm_expansions)

    def reset(self, grid: Grid, num_agents: int, cache: DistanceCache, seed: int) -> None:
        self.grid = grid
        self.cache = cache
        self.n = int(num_agents)
        self._nbr = grid.neighbors
        self._moves = odrm.moves_table(grid.neighbors)
        self._goals = np.full(self.n, -1, np.int64)
        self._dist = np.empty((self.n, grid.size), np.int32)
        self._lists: OrderedDict[int, list] = OrderedDict()
        self._max_lists = max(256, (64 * 2**20) // (8 * grid.size))
        self.reports: list[dict] = []
        self.last_report: dict = {}

    # ------------------------------------------------------------------ helpers
    def _refresh(self, goals: np.ndarray) -> None:
        changed = np.flatnonzero(goals != self._goals)
        for k in changed:
            self._dist[k] = self.cache.field(goals[k])
        if len(changed):
            self._goals = goals.copy()

    def _dlist(self, goal: int) -> list:
        lst = self._lists.get(goal)
        if lst is None:
            lst = self.cache.field(goal).tolist()
            self._lists[goal] = lst
            if len(self._lists) > self._max_lists:
                self._lists.popitem(last=False)
        else:
            self._lists.move_to_end(goal)
        return lst

    # ------------------------------------------------------------------ plan
    def plan(self, view: CloudView) -> np.ndarray:
        t0 = time.perf_counter()
        wall = self.budget == "wall"
        # the wall budget covers the whole call: keep a margin for turning the plan into logits
        deadline = t0 + self.tau_s - min(1e-3, 0.05 * self.tau_s) if wall else None
        max_expansions = None if wall else self.expansions
        n = self.n
        pos = np.asarray(view.positions, np.int64)
        goals = np.asarray(view.goals, np.int64)
        self._refresh(goals)
        known = np.flatnonzero(believed_unique(pos, view.last_seen))
        actions = np.zeros(n, np.int64)
        report = {"t": int(view.t), "odrm_ran": False, "windows": 0, "planned": 0, "status": "", "odrm_ms": 0.0,
                  "expansions": 0, "max_group": 0}
        if len(known):
            kp = pos[known]
            occupied = np.zeros(self.grid.size, bool)
            occupied[kp] = True
            a_star = shortest_moves(self._nbr, self._dist[known], kp, occupied)
            nxt = self._nbr[kp, a_star]
            actions[known] = a_star
            centers = predicted_conflicts(self._nbr, self._dist[known], kp, nxt, self.lookahead)
            report["windows"] = int(len(centers))
            answer = np.asarray(view.answer, bool)[known]
            inwin = answer & in_windows(self.grid.width, centers, kp, self.window)
            sel = np.flatnonzero(inwin)
            if len(sel) and (not wall or time.perf_counter() < deadline):
                others = np.flatnonzero(~inwin)
                ext = np.stack([kp[others], nxt[others]], axis=1).tolist()
                starts = kp[sel].tolist()
                g_sel = goals[known[sel]].tolist()
                dists = [self._dlist(g) for g in g_sel]
                fn = odrm.solve_deepening if self.deepening else odrm.solve
                res = fn(self._moves, dists, starts, g_sel, ext, horizon=self.horizon, epsilon=self.epsilon,
                         deadline=deadline, max_expansions=max_expansions)
                report.update(odrm_ran=True, planned=int(len(sel)), status=res.status,
                              odrm_ms=round(res.elapsed_s * 1e3, 3), expansions=int(res.expansions),
                              max_group=int(res.max_group), horizon=res.horizon or self.horizon)
                step = res.first_step()
                if step is not None:
                    step = np.asarray(step, np.int64)
                    rows = self._nbr[kp[sel]]  # (m, 5)
                    hit = rows == step[:, None]
                    ok = hit.any(axis=1)
                    actions[known[sel[ok]]] = np.argmax(hit[ok], axis=1)
        report["plan_ms"] = round((time.perf_counter() - t0) * 1e3, 3)
        self.last_report = report
        self.reports.append(report)
        return one_hot_logits(actions)

    # ------------------------------------------------------------------ reporting
    def step_report(self) -> dict:
        return dict(self.last_report)

    def summary(self) -> dict:
        r = self.reports
        if not r:
            return {"odrm": {"steps": 0}}
        ran = [x for x in r if x["odrm_ran"]]
        planned = np.array([x["planned"] for x in ran], np.float64) if ran else np.zeros(0)
        plan_ms = np.array([x["plan_ms"] for x in r], np.float64)
        return {"odrm": {
            "budget": f"{self.expansions} expansions" if self.budget == "expansions" else f"{self.tau_s * 1e3:g} ms wall",
            "steps": len(r),
            "ran": len(ran),
            "ran_frac": round(len(ran) / len(r), 4),
            "planned_mean": round(float(planned.mean()), 3) if len(planned) else 0.0,
            "planned_max": int(planned.max()) if len(planned) else 0,
            "windows_mean": round(float(np.mean([x["windows"] for x in r])), 3),
            "timeouts": sum(x["status"] in ("partial", "timeout") for x in ran),
            "no_plan": sum(x["status"] == "timeout" for x in ran),
            "plan_ms_mean": round(float(plan_ms.mean()), 3),
            "plan_ms_p50": round(float(np.median(plan_ms)), 3),
            "plan_ms_p99": round(float(np.percentile(plan_ms, 99)), 3),
        }}
