"""The figures: the reproduction's (TNCT against r_ch per setting, the per-step time, TNCT during
cloud training; the paper's layout, legible at a column width, PNG + SVG) and ``cdc bench odrm``'s
runtime-scaling figure (PNG)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from services.experiments.grids import SETTINGS
from services.experiments.stats import mean_ci95
from services.experiments.verdicts import local_lines, tnct_table


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, outdir: Path, stem: str, plt) -> list[str]:
    written = []
    for ext in ("png", "svg"):
        p = outdir / f"{stem}.{ext}"
        fig.savefig(p, dpi=200)
        written.append(str(p))
    plt.close(fig)
    return written


def _tnct_panel(ax, t: dict, m: str, n: int, ctrls, rchs, style) -> None:
    for c in ctrls:
        ys = [t.get((c, m, n, x)) for x in rchs]
        if any(y is None or len(y) < 2 for y in ys):
            continue
        mc = [mean_ci95(list(y.values())) for y in ys]
        mu = np.array([a for a, _ in mc])
        h = np.array([b for _, b in mc])
        color, marker = style.get(c, (None, "o"))
        ax.plot(rchs, mu, marker=marker, ms=2.5, lw=1.0, color=color, label=c)
        ax.fill_between(rchs, mu - h, mu + h, color=ax.lines[-1].get_color(), alpha=0.18, lw=0)


def tnct_figure(data: dict, setting: str, outdir: Path, plt, style) -> list[str]:
    """TNCT against r_ch, one panel per map (columns) and N (rows), 95 % bands."""
    t = tnct_table(data, setting)
    maps = sorted({k[1] for k in t})
    ns = sorted({k[2] for k in t})
    ctrls = sorted({k[0] for k in t})
    rchs = sorted({k[3] for k in t})
    fig, axs = plt.subplots(len(ns), len(maps), figsize=(7.0, 1.45 * len(ns) + 0.6), squeeze=False,
                            constrained_layout=True)
    for i, n in enumerate(ns):
        for j, m in enumerate(maps):
            ax = axs[i][j]
            _tnct_panel(ax, t, m, n, ctrls, rchs, style)
            if i == 0:
                ax.set_title(" ".join(m.split(":")[1:3]) if m.startswith("gen:") else m)
            if j == 0:
                ax.set_ylabel(f"TNCT, N={n}")
            if i == len(ns) - 1:
                ax.set_xlabel(r"$r_{ch}$")
            ax.grid(alpha=0.3, lw=0.4)
    handles, labels = axs[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="outside lower center", ncol=len(labels), frameon=False)
    fig.suptitle(f"TNCT vs r_ch, 95 % bands ({setting} settings)")
    return _save(fig, outdir, f"tnct-rch-{setting}", plt)


def runtime_figure(rt: list[dict], outdir: Path, plt, style) -> list[str]:
    """Per-step time against r_ch at the largest N, one line per controller and map."""
    fig, ax = plt.subplots(figsize=(3.4, 2.4), constrained_layout=True)
    nmax = max(r["agents"] for r in rt)
    for c in sorted({r["controller"] for r in rt}):
        for m, ls in zip(sorted({r["map"] for r in rt}, key=lambda m: (len(m), m)), ("-", "--")):
            pts = {}
            for r in rt:
                if r["controller"] == c and r["map"] == m and r["agents"] == nmax and r.get("step_ms") is not None:
                    pts.setdefault(r["rch"], []).append(r["step_ms"])
            xs = sorted(pts)
            color, marker = style.get(c, (None, "o"))
            ax.plot(xs, [np.median(pts[x]) for x in xs], ls=ls, marker=marker, ms=3, lw=1, color=color,
                    label=f"{c}, {m}")
    ax.set_xlabel(r"$r_{ch}$")
    ax.set_ylabel(f"per-step time, N={nmax} (ms, median)")
    ax.set_yscale("log")
    ax.legend(frameon=False)
    ax.grid(alpha=0.3, lw=0.4)
    return _save(fig, outdir, "runtime", plt)


def training_figure(data: dict, outdir: Path, plt, style) -> list[str]:
    """TNCT during cloud training (the paper's Fig. 4b): each run's evaluations with 95 % bands
    over the evaluation seeds, the local-only lines (local-gru, local-gru-noil) across."""
    runs = [t for t in data.get("reproduce/training/runs", []) if t["evals"]]
    if not runs:
        return []
    fig, ax = plt.subplots(figsize=(3.4, 2.4), constrained_layout=True)
    xmax = max(t["evals"][-1]["iteration"] for t in runs) + 1
    for t in runs:
        xs = np.array([e["iteration"] + 1 for e in t["evals"]])
        mc = [mean_ci95(list(e["tnct"].values())) for e in t["evals"]]
        mu, h = np.array([a for a, _ in mc]), np.nan_to_num(np.array([b for _, b in mc]))
        color, marker = style.get(t["run"], (None, "o"))
        ax.plot(xs, mu, marker=marker, ms=2.5, lw=1.0, color=color, label=t["run"])
        ax.fill_between(xs, mu - h, mu + h, color=ax.lines[-1].get_color(), alpha=0.18, lw=0)
    for c, by_seed in local_lines(data, runs).items():
        vals = list(by_seed.values())
        if len(vals) < 2:
            continue
        m, h = mean_ci95(vals)
        color, _ = style.get(c, (None, "o"))
        ax.axhline(m, ls="--", lw=0.9, color=color, label=f"{c} (no cloud)")
        ax.axhspan(m - h, m + h, color=ax.lines[-1].get_color(), alpha=0.12, lw=0)
    ax.set_xlim(0, xmax * 1.02)
    ax.set_xlabel("cloud training iteration")
    cell = next((t["cell"] for t in runs if t["cell"]), "")
    ax.set_ylabel("eval TNCT (mean, 95 % band)")
    ax.set_title(f"TNCT during cloud training\n{cell}, " + r"$r_{ch}$ = 0.5")
    ax.legend(frameon=False)
    ax.grid(alpha=0.3, lw=0.4)
    return _save(fig, outdir, "training", plt)


def figures(data: dict, outdir: Path) -> list[str]:
    """The reproduction's figures (PNG + SVG): the paths written."""
    from services.control_plane.plots import CONTROLLER_STYLE

    plt = _pyplot()
    outdir.mkdir(parents=True, exist_ok=True)
    plt.rcParams.update({"font.size": 7, "axes.titlesize": 7, "axes.labelsize": 7, "legend.fontsize": 6,
                         "xtick.labelsize": 6, "ytick.labelsize": 6})
    written = []
    for setting in SETTINGS:
        if data.get(f"reproduce/tnct/{setting}"):
            written += tnct_figure(data, setting, outdir, plt, CONTROLLER_STYLE)
    rt = data.get("reproduce/runtime/default", [])
    if rt:
        written += runtime_figure(rt, outdir, plt, CONTROLLER_STYLE)
    written += training_figure(data, outdir, plt, CONTROLLER_STYLE)
    return written


def odrm_scaling(rows: list[dict], path: str) -> str:
    """``cdc bench odrm``'s figure: odrm-astar's per-step time against r_ch per map, one panel per budget."""
    plt = _pyplot()

    budgets = list(dict.fromkeys(r["budget"] for r in rows))
    fig, axes = plt.subplots(1, len(budgets), figsize=(5.5 * len(budgets), 3.9), dpi=130, squeeze=False)
    for ax, budget in zip(axes[0], budgets):
        sub = [r for r in rows if r["budget"] == budget]
        tau = sub[0]["tau_ms"]  # None: an expansion budget (no wall-clock line to draw)
        for mp in dict.fromkeys(r["map"] for r in sub):
            rr = [r for r in sub if r["map"] == mp]
            x = [r["rch"] for r in rr]
            ax.plot(x, [r["step_ms_p50"] for r in rr], marker="o",
                    label=f"{mp} ({rr[0]['size']}, {rr[0]['cells']} free)")
            ax.fill_between(x, [r["step_ms_p10"] for r in rr], [r["step_ms_p90"] for r in rr], alpha=0.15)
        if tau is not None:
            ax.axhline(tau, color="k", ls="--", lw=0.8, label=f"budget tau = {tau:g} ms")
        ax.set_xlabel("channel ratio r_ch")
        ax.set_ylabel("odrm-astar cloud time per step (ms)")
        n = sub[0]["agents"] if sub else 0
        ax.set_title(f"ODrM*+A* per-step time, N = {n}, tau = {budget} (median, p10-p90)", fontsize=9)
        ax.legend(fontsize=7)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    Path(path).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path)
    plt.close(fig)
    return str(path)


