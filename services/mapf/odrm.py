"""ODrM*: M* subdimensional expansion with operator decomposition and recursive collision sets.

Written from the published algorithm: G. Wagner and H. Choset, "Subdimensional expansion for
multirobot path planning", Artificial Intelligence 219 (2015) (M*, inflated M*, rM*), and
C. Ferner, G. Wagner and H. Choset, "ODrM* optimal multirobot path planning in low dimensional
search spaces", ICRA 2013 (operator decomposition inside rM*).

**Search space.** A joint configuration of the planned agents at step ``t``. Each agent has an
individual optimal policy ``phi_i`` (the next cell along a shortest path, from its exact BFS
distance field). A search node expands only a *limited neighbourhood*:

- an agent in no collision set follows ``phi_i``;
- a collision set is a tuple of disjoint agent groups (bit masks). A group smaller than the
  planner's own agent set moves by the joint policy of a *sub-planner* for that group alone
  (the recursive split of rM*: independent groups are solved independently, and their joint
  policies are cached per configuration);
- when one group is the planner's whole agent set, the node is expanded by *operator
  decomposition*: one agent's move per expansion through intermediate nodes, so an A* over
  ``5^k`` joint moves becomes a search with branching factor 5. The order in which agents are
  assigned may differ per branch (every joint move is still generated exactly once): an agent
  whose cell the previous assignment took is assigned next, so a dead end (a displaced agent with
  nowhere to go) shows at once; this is what keeps dense one-step problems tractable.

A transition that collides adds the colliding agents to the collision set of its target and
back-propagates it to every predecessor (M*), re-opening them with the larger neighbourhood.

**Collisions** are those of our environment: two agents in one cell (vertex) and two agents
trading cells (edge swap). External agents (not planned here) are *moving obstacles* given by
their predicted cells ``ext[e][t]`` for ``t = 0..T``; a planned agent may not *move* into the
cell an external agent holds at ``t`` nor swap with one. Staying is never a collision with an
external agent (the environment blocks an agent that moves into a staying one), so "everyone
stays" is always a legal joint move and a bounded-horizon problem is always solvable.

**Cost.** Each agent pays 1 per step, except 0 for a step spent resting on its goal
(``u == v == goal``). The search stops at the first configuration with every agent on its goal
(and every external trajectory over), or, with ``horizon = W``, at step ``W`` with the exact
cost-to-go of the individual shortest paths (``sum_i d_i``) added: the windowed objective of
lifelong planners (conflicts are resolved inside the window, beyond it agents follow their
individual optimal paths). Both objectives are solved optimally at ``epsilon = 1``; with an
inflated heuristic ``epsilon > 1`` the cost is at most ``epsilon`` times optimal.

**Anytime.** Two budgets, checked at the same places (every expansion of every (sub-)planner and
during back-propagation): ``deadline``, a ``time.perf_counter()`` value (the search stops a little
before it, 6 % of the budget, at most 5 ms, to build the answer and free its graph), and
``max_expansions``, a count of expansions (the search stops when ``expansions`` reaches it: the
same answer on any machine under any load). Either or both may be given. On timeout it returns the best
partial plan (status "partial"): the path to the top-level configuration reached so far with the
least ``g + h`` (ties: the deepest). If the top level had not reached step 1 yet, the partial plan
is one step assembled from what is known: each group of the start node's collision set takes the
step its sub-planner found (its cached policy, or the first step of its own best partial plan) or
waits, the other agents follow their policies, and colliding moves are cancelled until the step is
collision-free. :func:`solve_deepening` solves windows ``W = 1, 2, ...`` in turn within one
budget (one deadline, one expansion count shared by all windows) and keeps the deepest one solved.
"""
from __future__ import annotations

import gc
import heapq
import itertools
import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np

INF = float("inf")
BIG = 2**29  # distances at or above this are unreachable (heuristics.UNREACHABLE is 2**30)


class _Timeout(Exception):
    pass


@dataclass
class OdrmResult:
    """What a solve produced.

    ``status``: "solved" (search completed; cost is within ``epsilon`` of optimal), "partial"
    (budget hit: deadline or expansion count; ``paths`` lead to the best configuration reached),
    "timeout" (budget hit before any step was planned), "infeasible" (no solution exists).
    """

    status: str
    paths: list[list[int]] | None  # per agent, cells at t = 0..T
    # cost of the returned plan's steps plus its tail: 0 at the goals, the exact cost-to-go of the
    # individual shortest paths at the horizon, the heuristic for a partial plan; inf without a plan
    cost: float
    expansions: int
    elapsed_s: float
    max_group: int = 0  # size of the largest collision group formed
    subplanners: int = 0
    horizon: int | None = None  # the window W the plan was made for

    @property
    def timed_out(self) -> bool:
        return self.status in ("partial", "timeout")

    def first_step(self) -> list[int] | None:
        """Cells at t = 1 (the move to execute), or None without a plan."""
        if not self.paths:
            return None
        return [p[1] if len(p) > 1 else p[0] for p in self.paths]


class _Node:
    __slots__ = ("key", "pos", "t", "g", "parent", "colset", "back", "sid", "ver", "fwd", "ctg", "h", "where")

    def __init__(self, key: tuple, pos: tuple, t: int, h: int):
        self.key = key
        self.pos = pos
        self.t = t
        self.h = h
        self.g = INF
        self.parent = None
        self.colset = ()
        # keys of predecessor nodes (M* back-propagation set). Keys, not nodes: the node graph then
        # has no reference cycles and is freed by reference counting, never by a GC pause.
        self.back = None
        self.sid = -1  # search id that set g
        self.ver = 0  # bumped whenever the node is (re)queued, stale heap entries are skipped
        self.fwd = None  # cached policy: next node on a solved path (sub-planners)
        self.ctg = 0.0  # cost-to-go along the cached path
        self.where = None  # cell -> agent index, built on the first operator-decomposition expansion


def merge_colsets(cs: tuple, add) -> tuple:
    """rM* union of collision sets: groups that share an agent are merged."""
    groups = list(cs)
    for m in add:
        new = m
        rest = []
        for g in groups:
            if g & new:
                new |= g
            else:
                rest.append(g)
        rest.append(new)
        groups = rest
    return tuple(sorted(groups))


def colset_subset(a: tuple, b: tuple) -> bool:
    """True when every group of ``a`` lies inside some group of ``b``."""
    for ga in a:
        for gb in b:
            if ga & ~gb == 0:
                break
        else:
            return False
    return True


def _bits(mask: int) -> list[int]:
    out = []
    i = 0
    while mask:
        if mask & 1:
            out.append(i)
        mask >>= 1
        i += 1
    return out


class _Ctx:
    """Shared by all (sub-)planners of one solve."""

    def __init__(self, moves, dists, goals, ext, horizon, epsilon, deadline, max_expansions=None):
        self.moves = moves
        self.dists = dists
        self.goals = goals
        self.horizon = horizon
        self.eps = float(epsilon)
        self.deadline = deadline
        # the expansion budget; the search stops with exactly this many expansions done
        self.max_expansions = INF if max_expansions is None else int(max_expansions)
        self.expansions = 0
        self.planners: dict[int, _Planner] = {}
        self.counter = itertools.count()
        self.max_group = 0
        # External agents: occupied cells and moves per step t >= 1.
        T = max((len(p) - 1 for p in ext), default=0)
        if horizon is not None:
            T = min(T, horizon)
        self.t_ext = T
        self.ext_v = [set() for _ in range(T + 1)]
        self.ext_e = [set() for _ in range(T + 1)]
        for p in ext:
            for t in range(1, min(len(p), T + 1)):
                self.ext_v[t].add(p[t])
                if p[t] != p[t - 1]:
                    self.ext_e[t].add((p[t - 1], p[t]))
        self.t_cap = horizon if horizon is not None else T

    def planner(self, mask: int) -> "_Planner":
        p = self.planners.get(mask)
        if p is None:
            p = _Planner(self, mask)
            self.planners[mask] = p
        return p

    def check_time(self) -> None:
        """Before an expansion: stop on either budget, else count the expansion."""
        if self.expansions >= self.max_expansions:
            raise _Timeout()
        self.expansions += 1
        if self.deadline is not None and time.perf_counter() > self.deadline:
            raise _Timeout()

    def check_deadline(self) -> None:
        """During back-propagation (no expansion): stop on either budget."""
        if self.expansions >= self.max_expansions:
            raise _Timeout()
        if self.deadline is not None and time.perf_counter() > self.deadline:
            raise _Timeout()


class _Planner:
    """An M* search over one group of agents (the top level, or a sub-planner of rM*)."""

    def __init__(self, ctx: _Ctx, mask: int):
        self.ctx = ctx
        self.mask = mask
        self.agents = _bits(mask)
        self.k = len(self.agents)
        self.index = {a: j for j, a in enumerate(self.agents)}
        self.goal = tuple(ctx.goals[a] for a in self.agents)
        self.dist = [ctx.dists[a] for a in self.agents]
        self.nodes: dict = {}
        self.sid = 0
        self._sub_idx: dict[int, list[int]] = {}
        self._policy = [dict() for _ in self.agents]
        self.best = None  # best configuration reached by the current search (anytime)
        self.heap = None
        self.root_key = None  # start of the current / last search

    # -------------------------------------------------------------- helpers
    def node(self, pos: tuple, t: int) -> _Node:
        ctx = self.ctx
        tc = t if t < ctx.t_cap else ctx.t_cap
        key = (pos, tc)
        n = self.nodes.get(key)
        if n is None:
            h = 0
            for d, c in zip(self.dist, pos):
                h += d[c]
            n = _Node(key, pos, tc, h)
            self.nodes[key] = n
        return n

    def phi(self, j: int, c: int) -> int:
        """Individual optimal policy of agent j (its shortest-path next cell)."""
        memo = self._policy[j]
        nxt = memo.get(c)
        if nxt is None:
            d = self.dist[j]
            best = c
            bd = d[c]
            for m in self.ctx.moves[c]:
                if d[m] < bd:
                    bd = d[m]
                    best = m
            memo[c] = nxt = best
        return nxt

    def sub_index(self, g: int) -> list[int]:
        idx = self._sub_idx.get(g)
        if idx is None:
            idx = [self.index[a] for a in _bits(g)]
            self._sub_idx[g] = idx
        return idx

    def tail(self, n: _Node):
        """Exact remaining cost if ``n`` ends the search, else None. (``n.t`` is the step clamped at
        ``t_cap``: at or beyond it nothing depends on time any more.)"""
        ctx = self.ctx
        t = n.t
        if ctx.horizon is not None and t >= ctx.horizon:
            return float(n.h)
        if n.fwd is not None:
            return n.ctg
        if ctx.horizon is None and n.h == 0 and t >= ctx.t_ext:
            return 0.0
        return None

    def collisions(self, old: tuple, new: Sequence[int], t: int) -> list[int]:
        """Masks of colliding agents for the joint move old -> new arriving at step t."""
        out = []
        agents = self.agents
        seen = {}
        where = {c: j for j, c in enumerate(old)}
        ext = t <= self.ctx.t_ext
        if ext:
            ev, ee = self.ctx.ext_v[t], self.ctx.ext_e[t]
        for j, c in enumerate(new):
            o = old[j]
            m = seen.get(c)
            if m is not None:
                out.append((1 << agents[j]) | (1 << agents[m]))
            else:
                seen[c] = j
            if c != o:
                m = where.get(c)
                if m is not None and m != j and new[m] == o:
                    if m > j:  # each swap once
                        out.append((1 << agents[j]) | (1 << agents[m]))
                if ext and (c in ev or (c, o) in ee):
                    out.append(1 << agents[j])
        return out

    def step_cost(self, old: tuple, new: Sequence[int]) -> int:
        cost = 0
        for o, c, gl in zip(old, new, self.goal):
            if not (o == c == gl):
                cost += 1
        return cost

    # -------------------------------------------------------------- policy (sub-planner use)
    def get_step(self, pos: tuple, t: int):
        """The joint policy of this group: its next configuration from (pos, t), or None."""
        n = self.node(pos, t)
        ctx = self.ctx
        if n.fwd is None:
            if ctx.horizon is None and n.h == 0 and t >= ctx.t_ext:
                return pos  # resting on the goals
            if not self.search(pos, t):
                return None
        return n.fwd.pos

    # -------------------------------------------------------------- search
    def search(self, start: tuple, t0: int, top: bool = False) -> bool:
        """A* (M*) from (start, t0) to a terminal node; on success caches forward pointers."""
        ctx = self.ctx
        eps = ctx.eps
        self.sid += 1
        sid = self.sid
        root = self.node(start, t0)
        root.g = 0.0
        root.parent = None
        root.sid = sid
        root.ver += 1
        heap = self.heap = []  # on the planner: freed with the graph when the solve ends
        tl = self.tail(root)
        heap.append((tl if tl is not None else eps * root.h, root.h, next(ctx.counter), root, root.ver))
        self.best = None
        self.root_key = root.key
        nodes_full = self.mask
        while heap:
            f, _, _, item, ver = heapq.heappop(heap)
            ctx.check_time()
            if type(item) is tuple:  # intermediate OD node (stale once its root was re-queued)
                if ver == item[0].ver:
                    self._expand_od(item, heap, sid, top)
                continue
            n = item
            if ver != n.ver or n.sid != sid:
                continue
            t = n.t
            tl = self.tail(n)
            if tl is not None:
                self._finish(n, tl)
                return True
            cs = n.colset
            if cs and cs[0] == nodes_full:
                # operator decomposition over the whole group: first agent's moves
                self._expand_od((n, 0, (-1,) * self.k, n.g, n.h, 0), heap, sid, top)
                continue
            # single limited neighbour: policies, sub-planner joint policies for groups
            new = [0] * self.k
            in_set = 0
            ok = True
            for g in cs:
                in_set |= g
                idx = self.sub_index(g)
                sub = ctx.planner(g)
                step = sub.get_step(tuple(n.pos[j] for j in idx), t)
                if step is None:
                    ok = False
                    break
                for j, c in zip(idx, step):
                    new[j] = c
            if not ok:
                continue
            for j, a in enumerate(self.agents):
                if not (in_set >> a) & 1:
                    new[j] = self.phi(j, n.pos[j])
            new = tuple(new)
            self._relax(n, new, t + 1, self.collisions(n.pos, new, t + 1), heap, sid, top)
        return False

    def _relax(self, n: _Node, new: tuple, t: int, psi: list, heap, sid, top, cost=None):
        ctx = self.ctx
        m = self.node(new, t)
        if m.back is None:
            m.back = set()
        m.back.add(n.key)
        if psi:
            m.colset = merge_colsets(m.colset, psi)
        if m.colset:
            self._backprop(n, m.colset, heap, sid)
        if psi:
            return
        if cost is None:
            cost = self.step_cost(n.pos, new)
        g = n.g + cost
        if m.sid != sid or g < m.g:
            m.g = g
            m.sid = sid
            m.parent = n
            m.ver += 1
            tl = self.tail(m)
            f = g + tl if tl is not None else g + ctx.eps * m.h
            heapq.heappush(heap, (f, m.h, next(ctx.counter), m, m.ver))
            if m is not self.nodes[self.root_key]:
                key = (g + (tl if tl is not None else m.h), -t)
                if self.best is None or key < self.best[0]:
                    self.best = (key, m)

    def _backprop(self, n: _Node, cs: tuple, heap, sid) -> None:
        stack = [(n, cs)]
        eps = self.ctx.eps
        ctx = self.ctx
        while stack:
            v, c = stack.pop()
            if colset_subset(c, v.colset):
                continue
            ctx.check_deadline()
            v.colset = merge_colsets(v.colset, c)
            for g in v.colset:
                k = g.bit_count()
                if k > self.ctx.max_group:
                    self.ctx.max_group = k
            if v.sid == sid and v.g < INF:
                v.ver += 1
                heapq.heappush(heap, (v.g + eps * v.h, v.h, next(self.ctx.counter), v, v.ver))
            if v.back:
                nodes = self.nodes
                for w in v.back:
                    stack.append((nodes[w], v.colset))

    def _expand_od(self, item: tuple, heap, sid, top) -> None:
        """Operator decomposition: assign one more agent's move.

        item = (root, assigned mask, new cells (-1 = unassigned), g, h, agent to assign). The order in
        which agents are assigned may differ between branches (each complete joint move is still
        generated exactly once): an agent whose cell was just taken by the previous assignment is
        assigned next (it cannot stay, so a dead end shows at once, at its cause), otherwise the
        unassigned agent with the lowest index.
        """
        root, amask, newpos, g, h, j = item
        if root.sid != sid:
            return
        ctx = self.ctx
        t = root.t + 1
        rpos = root.pos
        where = root.where
        if where is None:
            where = root.where = {c: i for i, c in enumerate(rpos)}
        o = rpos[j]
        d = self.dist[j]
        goal = self.goal[j]
        ext = t <= ctx.t_ext
        if ext:
            ev, ee = ctx.ext_v[t], ctx.ext_e[t]
        amask2 = amask | (1 << j)
        full = (1 << self.k) - 1
        last = amask2 == full
        eps = ctx.eps
        for c in ctx.moves[o]:
            if c in newpos:
                continue  # vertex: taken by an agent already assigned
            m = where.get(c) if c != o else None
            if c != o:
                if m is not None and (amask >> m) & 1 and newpos[m] == o:
                    continue  # swap with an agent already assigned
                if ext and (c in ev or (c, o) in ee):
                    continue
            dc = d[c]
            if dc >= BIG:
                continue
            g2 = g + (0 if (c == o == goal) else 1)
            h2 = h - d[o] + dc
            np2 = newpos[:j] + (c,) + newpos[j + 1:]
            if last:
                self._relax(root, np2, t, [], heap, sid, top, cost=g2 - root.g)
                continue
            if m is not None and not (amask2 >> m) & 1:
                nxt = m  # displaced: it must move, assign it now
            else:
                rest = ~amask2 & full
                nxt = (rest & -rest).bit_length() - 1
            heapq.heappush(heap, (g2 + eps * h2, h2, next(ctx.counter), (root, amask2, np2, g2, h2, nxt), root.ver))

    def _finish(self, n: _Node, tail: float) -> None:
        path = []
        v = n
        while v is not None:
            path.append(v)
            v = v.parent
        path.reverse()
        # Cost from the path itself: with an inflated heuristic a node may be re-opened with a lower g
        # after its descendants were generated, so n.g can overestimate the path's cost.
        ctg = [0.0] * len(path)
        acc = float(tail)
        ctg[-1] = acc
        for q in range(len(path) - 2, -1, -1):
            acc += self.step_cost(path[q].pos, path[q + 1].pos)
            ctg[q] = acc
        self.solution = (path, ctg[0])
        # cache the policy along the path (valid for this group's own sub-problem)
        for q, (a, b) in enumerate(zip(path, path[1:])):
            if a.fwd is None:
                a.fwd = b
                a.ctg = ctg[q]


def solve(moves, dists: Sequence, starts: Sequence[int], goals: Sequence[int], ext: Sequence[Sequence[int]] = (),
          horizon: int | None = None, epsilon: float = 1.0, deadline: float | None = None,
          budget_s: float | None = None, max_expansions: int | None = None) -> OdrmResult:
    """Solve one ODrM* instance.

    moves[c]: the cells reachable from cell c in one step, c itself included (a list of tuples);
    dists[i][c]: agent i's shortest-path distance from c to its goal (>= 2**29: unreachable);
    ext: external agents' predicted cells per step (index 0 = now); horizon: window length W or
    None to plan until every agent rests on its goal; epsilon >= 1: heuristic inflation;
    deadline (a perf_counter value) or budget_s: the wall-clock budget; max_expansions: the
    expansion budget (a count >= 0, deterministic); None: no such budget.
    """
    t_start = time.perf_counter()
    if budget_s is not None:
        deadline = t_start + budget_s if deadline is None else min(deadline, t_start + budget_s)
    if epsilon < 1.0:
        raise ValueError("epsilon must be >= 1")
    if max_expansions is not None and (isinstance(max_expansions, bool) or int(max_expansions) != max_expansions
                                       or max_expansions < 0):
        raise ValueError(f"max_expansions: must be a non-negative integer or None, got {max_expansions!r}")
    k = len(starts)
    starts = tuple(int(s) for s in starts)
    goals = [int(g) for g in goals]
    if len(set(starts)) != k:
        raise ValueError("starts must be distinct cells")
    search_deadline = deadline
    if deadline is not None:  # keep time for building the answer and freeing the graph
        search_deadline = deadline - min(5e-3, max(2e-4, 0.06 * (deadline - t_start)))
    ctx = _Ctx(moves, dists, goals, [list(map(int, p)) for p in ext], horizon, epsilon, search_deadline,
               max_expansions)
    if k == 0:
        return OdrmResult("solved", [], 0.0, 0, 0.0)
    for i in range(k):
        if dists[i][starts[i]] >= BIG:
            return OdrmResult("infeasible", None, INF, 0, time.perf_counter() - t_start)
    top = _Planner(ctx, (1 << k) - 1)
    ctx.planners[top.mask] = top
    gc_was = gc.isenabled()
    gc.disable()  # the search allocates many small objects; a collection pause would break the budget
    try:
        return _run(ctx, top, starts, k, t_start)
    finally:
        # Free the search graph now, with the collector still off: freeing is cheaper than having
        # the collector walk hundreds of thousands of live objects on its next pass, and it stays
        # inside the budget (the search stops a little before the deadline for this). The planner
        # <-> context link is the graph's only reference cycle.
        for p in ctx.planners.values():
            p.nodes = None
            p.heap = None
        ctx.planners = {}
        del top
        if gc_was:
            gc.enable()


def _run(ctx: _Ctx, top: "_Planner", starts: tuple, k: int, t_start: float) -> OdrmResult:
    try:
        ok = top.search(starts, 0, top=True)
    except _Timeout:
        if top.best is None:
            step = _fallback_step(ctx, top, starts)
            el = time.perf_counter() - t_start
            if step is None:
                return OdrmResult("timeout", None, INF, ctx.expansions, el, ctx.max_group, len(ctx.planners) - 1)
            cost = top.step_cost(starts, step) + sum(d[c] for d, c in zip(top.dist, step))
            return OdrmResult("partial", [[a, b] for a, b in zip(starts, step)], float(cost), ctx.expansions, el,
                              ctx.max_group, len(ctx.planners) - 1)
        n = top.best[1]
        path = []
        v = n
        while v is not None:
            path.append(v.pos)
            v = v.parent
        path.reverse()
        tl = top.tail(n)
        cost = sum(top.step_cost(a, b) for a, b in zip(path, path[1:])) + (tl if tl is not None else n.h)
        paths = [[p[i] for p in path] for i in range(k)]
        el = time.perf_counter() - t_start
        return OdrmResult("partial", paths, float(cost), ctx.expansions, el, ctx.max_group, len(ctx.planners) - 1)
    el = time.perf_counter() - t_start
    if not ok:
        return OdrmResult("infeasible", None, INF, ctx.expansions, el, ctx.max_group, len(ctx.planners) - 1)
    path, total = top.solution
    paths = [[v.pos[i] for v in path] for i in range(k)]
    return OdrmResult("solved", paths, float(total), ctx.expansions, el, ctx.max_group, len(ctx.planners) - 1)


def _first_step(planner: "_Planner", key: tuple):
    """The next configuration planner knows from the node ``key``: its cached policy, else the first
    step towards the best configuration of an interrupted search started there, else None."""
    n = planner.nodes.get(key)
    if n is None:
        return None
    if n.fwd is not None:
        return n.fwd.pos
    if planner.root_key == key and planner.best is not None:
        v = planner.best[1]
        while v.parent is not None and v.parent is not n:
            v = v.parent
        if v.parent is n:
            return v.pos
    return None


def _fallback_step(ctx: _Ctx, top: "_Planner", starts: tuple):
    """Anytime answer when the deadline hits before the top level reached step 1.

    The collision set of the start node splits the agents into groups. A group takes the step its
    sub-planner knows (a cached policy, or the first step of the best partial plan of its
    interrupted search); a group without one waits; the agents in no group take their individual
    policies. Groups were not yet reconciled, so moves that still collide are then cancelled (the
    agent stays) until the joint step is collision-free.
    """
    new = [top.phi(j, c) for j, c in enumerate(starts)]
    root = top.nodes.get((starts, 0))
    if root is not None:
        for g in root.colset:
            idx = top.sub_index(g)
            sub = ctx.planners.get(g) if g != top.mask else top
            step = _first_step(sub, (tuple(starts[j] for j in idx), 0)) if sub is not None else None
            for q, j in enumerate(idx):
                new[j] = step[q] if step is not None else starts[j]
    return tuple(_repair(ctx, starts, new))


def _repair(ctx: _Ctx, old: tuple, new: list) -> list:
    """Cancel colliding moves (the agent stays) until the step old -> new is collision-free: of several
    movers into one free cell the first keeps its move; swaps and moves into a staying agent's cell or
    an external agent's cell are cancelled."""
    ext = 1 <= ctx.t_ext
    ev, ee = (ctx.ext_v[1], ctx.ext_e[1]) if ext else (set(), set())
    k = len(old)
    where = {c: j for j, c in enumerate(old)}
    changed = True
    while changed:
        changed = False
        claim = {}
        for j in range(k):
            if new[j] == old[j]:
                claim[new[j]] = j
        for j in range(k):
            c, o = new[j], old[j]
            if c == o:
                continue
            m = where.get(c)
            if (c in claim or (ext and (c in ev or (c, o) in ee))
                    or (m is not None and new[m] == o)):
                new[j] = o
                changed = True
                continue
            claim[c] = j
    return new


# ------------------------------------------------------------------ grid helpers
def moves_table(neighbors: np.ndarray) -> list[tuple]:
    """Per cell: the cells reachable in one step (itself first), from Grid.neighbors."""
    out = []
    for row in neighbors.tolist():
        if row[0] < 0:
            out.append(())
        else:
            out.append(tuple(c for c in row if c >= 0))
    return out


def path_cost(paths: Sequence[Sequence[int]], goals: Sequence[int]) -> int:
    """Cost of a joint plan under the ODrM* cost (1 per step, 0 resting on the goal)."""
    cost = 0
    for p, g in zip(paths, goals):
        for a, b in zip(p, p[1:]):
            if not (a == b == g):
                cost += 1
    return cost


def plan_conflicts(paths: Sequence[Sequence[int]], ext: Sequence[Sequence[int]] = ()) -> list[tuple]:
    """Vertex/swap conflicts of a joint plan (and with external agents): list of (kind, t, i, j)."""
    out = []
    T = max((len(p) for p in paths), default=0)

    def at(p, t):
        return p[t] if t < len(p) else p[-1]

    for t in range(1, T):
        cells = {}
        for i, p in enumerate(paths):
            c = at(p, t)
            if c in cells:
                out.append(("vertex", t, cells[c], i))
            cells[c] = i
            for j in range(i + 1, len(paths)):
                q = paths[j]
                if at(p, t) == at(q, t - 1) and at(q, t) == at(p, t - 1) and at(p, t) != at(p, t - 1):
                    out.append(("edge", t, i, j))
        for e, q in enumerate(ext):
            if t >= len(q):
                continue
            for i, p in enumerate(paths):
                if at(p, t) == at(p, t - 1):
                    continue
                if at(p, t) == q[t] or (at(p, t) == q[t - 1] and q[t] == at(p, t - 1)):
                    out.append(("ext", t, i, e))
    return out


def solve_deepening(moves, dists: Sequence, starts: Sequence[int], goals: Sequence[int],
                    ext: Sequence[Sequence[int]] = (), horizon: int = 4, epsilon: float = 1.0,
                    deadline: float | None = None, budget_s: float | None = None,
                    max_expansions: int | None = None) -> OdrmResult:
    """Anytime over the horizon: solve windows W = 1, 2, ..., ``horizon`` in turn within one budget and
    return the deepest one solved (or, if even W = 1 was cut short, its partial plan). ``horizon`` on
    the result's ``horizon`` attribute says which window it is. The budget is shared: one deadline,
    and ``max_expansions`` counts the expansions of all windows together (each window gets what the
    earlier ones left)."""
    t_start = time.perf_counter()
    if budget_s is not None:
        deadline = t_start + budget_s if deadline is None else min(deadline, t_start + budget_s)
    best = None
    expansions = 0
    for w in range(1, int(horizon) + 1):
        left = None if max_expansions is None else max(0, int(max_expansions) - expansions)
        r = solve(moves, dists, starts, goals, ext, horizon=w, epsilon=epsilon, deadline=deadline,
                  max_expansions=left)
        expansions += r.expansions
        if r.status == "solved" or best is None:
            best = r
            best.horizon = w
        if r.status != "solved":
            break
    best.expansions = expansions
    best.elapsed_s = time.perf_counter() - t_start
    return best
