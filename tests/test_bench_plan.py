"""``cdc bench plan`` on a tiny grid: real episodes through the sweep store, a report whose paired
differences are the stored per-seed TNCTs', a resumed run that runs nothing, a partial report that
names its missing cells, and one-line errors naming the flag."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from services.cli import main
from services.experiments.stats import paired_diff
from services.experiments.sweeps import stored_cells

MAP = "gen:random:16x16:0.2:seed=1"
TINY = ["bench", "plan", "--maps", MAP, "--agents", "16", "--seeds", "0,1", "--steps", "16", "--rch", "0,1"]


def _stored_tnct(data: Path) -> dict[tuple, int]:
    """(controller, local, dl_budget, r_ch, seed) -> TNCT, read from the store itself."""
    out = {}
    for cells in stored_cells(data, "bench-plan/").values():
        for c in cells:
            cfg = c["config"]
            assert c["status"] == "completed"
            out[(cfg["controller"], cfg["local"], cfg["radio"].get("dl_budget"), cfg["rch"], cfg["seed"])] = c["tnct"]
    return out


@pytest.fixture(scope="module")
def ran(tmp_path_factory):
    data = tmp_path_factory.mktemp("bench-plan")
    out = data / "report.json"
    assert main(TINY + ["--data-dir", str(data / "store"), "--out", str(out)]) == 0
    return data, json.loads(out.read_text())


def test_report_is_the_stored_episodes(ran):
    data, rep = ran
    tn = _stored_tnct(data / "store")
    # local-gru once per seed; hybrid-plan at r_ch 0 and 1; four baselines and the scatter ablation
    # at r_ch 1 (no snr at 0 / 1)
    assert len(tn) == 2 * (1 + 2 + 4 + 1)
    rows = {r["rch"]: r for r in rep["grid"]}
    assert set(rows) == {0.0, 1.0}
    local = [tn[("local-gru", None, None, 0.0, s)] for s in (0, 1)]
    for r, row in rows.items():
        hp = [tn[("hybrid-plan", None, "binding", r, s)] for s in (0, 1)]
        assert row["hybrid-plan"]["per_seed"] == hp and row["local-gru"]["per_seed"] == local
        assert row["vs_local-gru"] == paired_diff(hp, local)
        assert all(v > 0 for v in hp + local)  # real episodes complete tasks
    r1 = rows[1.0]
    hp1 = r1["hybrid-plan"]["per_seed"]
    for variant, key in (("pibt", ("pibt", None, "binding")), ("pibt+local-gru", ("pibt", "local-gru", "binding")),
                         ("odrm-astar", ("odrm-astar", None, "binding")), ("pibt-full-dl", ("pibt", None, "k_o"))):
        other = [tn[(*key, 1.0, s)] for s in (0, 1)]
        assert r1[variant]["per_seed"] == other
        assert r1[f"vs_{variant}"] == paired_diff(hp1, other)
    scatter = [tn[("hybrid-plan-scatter", None, "binding", 1.0, s)] for s in (0, 1)]
    assert rep["clustering"] == [{"map": MAP, "agents": 16, "rch": 1.0, "clustered": r1["hybrid-plan"],
                                  "scatter": r1["hybrid-plan-scatter"], "vs_scatter": paired_diff(hp1, scatter)}]
    # r_ch 0: hybrid-plan is local-gru with a silent link, seed for seed
    assert rows[0.0]["hybrid-plan"]["per_seed"] == local
    assert rep["verdicts"]["hybrid-plan >= local-gru in every cell"]["equal at r_ch 0"].startswith("1/1")
    assert rep["missing"] == []
    assert rep["odrm"]["odrm_budget"] == "expansions"  # the load-independent budget, set on its cells
    assert r1["hybrid-plan_cloud_ms_p50"] > 0
    md = (data / "report.md").read_text()
    assert f"| {MAP} | 16 | 1 |" in md and "Missing: none" in md


def test_rerun_resumes_and_partial_report_names_missing(ran, capsys):
    data, _ = ran
    store = data / "store"
    before = _stored_tnct(store)
    # the same grid again: nothing runs, the same results come back
    assert main(TINY + ["--data-dir", str(store), "--json", "--only", "local-gru,hybrid-plan"]) == 0
    again = json.loads(capsys.readouterr().out)
    assert _stored_tnct(store) == before
    assert {r["rch"] for r in again["grid"]} == {0.0, 1.0}
    # a wider grid reported without running: the r_ch 0.5 cells and seed 2 are named as missing
    assert main(["bench", "plan", "--maps", MAP, "--agents", "16", "--seeds", "0-2", "--steps", "16",
                 "--rch", "0,0.5,1", "--only", "local-gru,hybrid-plan", "--data-dir", str(store), "--no-run",
                 "--json"]) == 0
    part = json.loads(capsys.readouterr().out)
    miss = {(m["variant"], m["rch"], tuple(m["seeds"])) for m in part["missing"]}
    assert ("hybrid-plan", 0.5, (0, 1, 2)) in miss and ("hybrid-plan", 1.0, (2,)) in miss
    assert ("local-gru", 0.0, (2,)) in miss
    assert part["grid"] == []  # no cell holds every requested seed
    assert part["verdicts"]["hybrid-plan >= local-gru in every cell"]["verdict"].startswith("undecided")


def test_onboard_moves_only_the_hybrid_plan_variants_to_other_edges(ran, capsys):
    """``--onboard local-astar`` in the same store: hybrid-plan's cells gain ``local``, local-gru's
    episodes are the stored ones (nothing re-run), and the report pairs the new hybrid-plan on them."""
    data, rep = ran
    store = data / "store"
    before = _stored_tnct(store)
    assert main(TINY + ["--data-dir", str(store), "--json", "--only", "local-gru,hybrid-plan",
                        "--onboard", "local-astar"]) == 0
    out = json.loads(capsys.readouterr().out)
    tn = _stored_tnct(store)
    new = {k: v for k, v in tn.items() if k not in before}
    assert {k[:3] for k in new} == {("hybrid-plan", "local-astar", "binding")} and len(new) == 4
    assert out["hybrid-plan on board"] == "local-astar"
    local = [tn[("local-gru", None, None, 0.0, s)] for s in (0, 1)]
    for row in out["grid"]:
        hp = [tn[("hybrid-plan", "local-astar", "binding", row["rch"], s)] for s in (0, 1)]
        assert row["hybrid-plan"]["per_seed"] == hp and row["local-gru"]["per_seed"] == local
        assert row["vs_local-gru"] == paired_diff(hp, local)
    # at r_ch 0 the plan over local-astar edges is local-astar, not local-gru: the report says so
    rows = {r["rch"]: r for r in out["grid"]}
    eq0 = out["verdicts"]["hybrid-plan >= local-gru in every cell"]["equal at r_ch 0"]
    tied = rows[0.0]["vs_local-gru"]["tied"] == 2
    assert eq0.startswith("1/1" if tied else "0/1")


@pytest.mark.parametrize("flags, named", [
    (["--onboard", "pibt"], "--onboard"),
    (["--onboard", "no-such-controller"], "--onboard"),
    (["--maps", "no-such-map"], "--maps"),
    (["--only", "hybrid-plan-noresid"], "--only"),
    (["--agents", ""], "--agents"),
    (["--seeds=-1,2"], "--seeds"),
    (["--seeds", "3"], "--seeds"),
    (["--rch", "1.5"], "--rch"),
])
def test_bad_input_is_one_line_naming_the_flag(flags, named, tmp_path, capsys):
    assert main(["bench", "plan", "--data-dir", str(tmp_path), "--no-run", *flags]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and named in err
