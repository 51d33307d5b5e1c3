"""``cdc reproduce``: the verdict rules on constructed data, and a real tiny part run through the
queue, resumed, and reported (tables, verdicts, PNG + SVG figures)."""
from __future__ import annotations

import json

import pytest

from services.experiments.grids import part_sweeps, training_plan
from services.experiments.verdicts import tnct_table, verdicts

from tests.conftest import assert_usage_error, run_cdc, start_cdc


def _usage_errors(*cases):
    """Bad-input runs ``(field, argv)``, started together (they overlap on the cores): each exits 2
    with one line naming its field."""
    procs = [(field, start_cdc(*argv)) for field, argv in cases]
    for field, p in procs:
        _, err = p.communicate(timeout=120)
        assert_usage_error(p.returncode, err, field)


def _rows(ctrl, m, n, rch, tncts, **extra):
    return [dict(controller=ctrl, map=m, agents=n, rch=rch, seed=s, tnct=v, **extra) for s, v in enumerate(tncts)]


def test_verdicts_on_constructed_data():
    comm, free = [], []
    for x, base in ((0.0, 10), (0.5, 30), (1.0, 40)):  # rising, diminishing
        comm += _rows("hybrid", "M", 8, x, [base + 2, base + 3, base + 1])
        comm += _rows("odrm-astar", "M", 8, x, [base - 5, base - 4, base - 6] if x < 1 else [base + 9, base + 8, base + 10])
    free += _rows("local-gru", "M", 8, 0.0, [10, 11, 9])
    free += _rows("astar-plain", "M", 8, 0.0, [20, 20, 20])
    data = {"reproduce/tnct/default": comm, "reproduce/tnct/free": free}
    t = tnct_table(data, "default")
    assert t[("local-gru", "M", 8, 1.0)] == {0: 10, 1: 11, 2: 9}  # a channel-free controller at every r_ch
    v = verdicts(data)["default"]
    assert v["C1"]["holds"] == 1 and v["C1"]["cells"][0]["rises"] and v["C1"]["cells"][0]["diminishing"]
    c2 = {c["rch"]: c for c in v["C2"]["cells"]}
    assert c2[0.5]["holds"] and c2[0.5]["mean"] == pytest.approx(35 - 35 + 2 + 5)  # hybrid 32 vs odrm 25
    assert not c2[1.0]["holds"]  # odrm 9 ahead on every seed
    assert v["C2"]["holds"] == 1 and v["C2"]["of"] == 2
    assert v["C3"]["local-gru"]["holds"] == 3  # hybrid >= local-gru at 0, 0.5, 1
    assert v["C3"]["astar-plain"]["holds"] == 2 and v["C3"]["astar-plain"]["of"] == 3  # 12 < 20 at r_ch 0
    assert "literal" not in verdicts(data)  # not run: not reported as if it were
    free = _rows("local-gru", "M", 8, 0.0, [10, 11, 9]) + _rows("local-gru-noil", "M", 8, 0.0, [5, 6, 4])
    v = verdicts({"reproduce/ablation/free": free})
    assert v["C5"]["local_gru_vs_noil"]["mean"] == 5 and "C5_literal" not in v  # the free pair is no setting's


def test_grids_are_the_papers():
    s = {sw["name"]: sw for sw in part_sweeps("tnct")}
    assert set(s) == {"reproduce/tnct/free", "reproduce/tnct/default", "reproduce/tnct/literal"}
    g = s["reproduce/tnct/default"]["grid"]
    assert g["map"] == ["empty-48-48", "random-32-32-20", "random-64-64-20", "maze-32-32-4", "den312d"]
    assert g["agents"] == [32, 64, 128, 256] and g["rch"] == [0.0, 0.25, 0.5, 0.75, 1.0] and len(g["seed"]) == 5
    assert set(s["reproduce/tnct/free"]["grid"]["controller"]) | set(g["controller"]) == {
        "astar-plain", "local-astar", "odrm-astar", "pibt", "local-gru", "hybrid"}
    assert s["reproduce/tnct/literal"]["base"]["radio"] == {"blocklength": "tpkt"}
    assert s["reproduce/tnct/literal"]["base"]["scheduler"] == "submodular-ul-paper"
    assert s["reproduce/tnct/default"]["base"]["steps"] == 128


@pytest.mark.slow
def test_a_part_runs_resumes_and_reports(tmp_path):
    data = tmp_path / "runs"
    args = ["reproduce", "allocator", "--quick", "--seeds", "2", "--steps", "6", "--data-dir", data, "--workers", "2"]
    r = run_cdc(*args, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "reproduce/allocator/default: {'completed': 10}" in r.stderr  # 5 allocators x 2 seeds at r_ch 0.5
    r = run_cdc(*args, timeout=120)  # again: the sweep is resumed, nothing runs twice
    assert r.returncode == 0 and "resuming" in r.stderr, r.stderr
    _usage_errors(("--data-dir", ["reproduce", "allocator", "--quick", "--seeds", "2", "--steps", "7",
                                  "--data-dir", data]),  # another grid on the same store
                  ("--data-dir", ["reproduce", "report", "--data-dir", tmp_path / "none", "--out", tmp_path / "x.md"]),
                  ("--seeds", ["reproduce", "tnct", "--seeds", "1", "--data-dir", data]))
    out = tmp_path / "docs" / "results.md"
    r = run_cdc("reproduce", "report", "--data-dir", data, "--out", out, timeout=120)
    assert r.returncode == 0, r.stderr
    text = out.read_text()
    assert "## C6 UL allocators" in text and "| C2 `hybrid` ≥ `odrm-astar` at r_ch > 0 | not run | not run |" in text
    v = json.loads(out.with_suffix(".json").read_text())
    # per r_ch, each of the 3 other allocators against each of the 2 greedy ones
    assert len(v["C6"]) == 3 * 2 and all(c["seeds"] == 2 and c["rch"] == 0.5 for c in v["C6"])
    assert {(c["greedy"], c["other"]) for c in v["C6"]} == {
        (g, o) for g in ("submodular-ul", "submodular-ul-paper") for o in ("round-robin", "random-k", "topk-snr")}
    assert len(v["C6_literal"]) == 3 * 2 and "## C6 UL allocators (literal settings" in text  # both settings


def test_runtime_verdict_reads_the_exponent_in_n_and_the_map_ratio():
    rows = []
    for m, scale in (("random-32-32-20", 1.0), ("random-64-64-20", 1.1)):
        for n in (64, 128, 256):
            for s in range(3):
                rows.append(dict(controller="hybrid", map=m, agents=n, rch=1.0, seed=s, tnct=0, step_ms=0.1 * n * scale))
                rows.append(dict(controller="odrm-astar", map=m, agents=n, rch=1.0, seed=s, tnct=0,
                                 step_ms=0.001 * n ** 2 * (2.0 if m.startswith("random-64") else 1.0)))
    c4 = verdicts({"reproduce/runtime/default": rows})["C4"]
    assert c4["exponent_in_n"]["hybrid"] == pytest.approx(1.0, abs=1e-6)
    assert c4["exponent_in_n"]["odrm-astar"] == pytest.approx(2.0, abs=1e-6)
    assert c4["ratio_second_over_first_map"] == {"hybrid": pytest.approx(1.1), "odrm-astar": pytest.approx(2.0)}


def test_service_and_training_parts_are_the_papers():
    (sv,) = part_sweeps("service")
    assert sv["grid"]["mode"] == ["batch", "service"] and len(sv["grid"]["seed"]) == 3
    assert set(sv["grid"]["controller"]) == {"local-astar", "local-gru", "pibt", "odrm-astar", "hybrid"}
    assert sv["base"]["tpkt"] == 0.1 and sv["base"]["scheduler"] == "submodular-ul"
    plan = training_plan()
    assert set(plan["runs"]) == {"hybrid", "hybrid-noeem"}
    assert plan["runs"]["hybrid"]["eem"] is True and plan["runs"]["hybrid-noeem"]["eem"] is False
    assert plan["runs"]["hybrid"]["maps"] == ("random-64-64-20",)  # the paper's "64x64 random map"
    assert plan["runs"]["hybrid"]["eval_cells"] == ("random-64-64-20/256",)
    assert plan["runs"]["hybrid"]["wall_budget_s"] >= 1e9  # a fixed iteration count: reproducible anywhere
    b = plan["baselines"]
    assert b["grid"]["seed"] == list(plan["runs"]["hybrid"]["eval_seeds"]) and b["base"]["agents"] == 256


@pytest.mark.slow
def test_training_and_service_parts_run_resume_and_report(tmp_path):
    data = tmp_path / "runs"
    r = run_cdc("reproduce", "training", "--quick", "--data-dir", data, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "reproduce/training/hybrid: done at iteration 3" in r.stderr
    assert "reproduce/training/baselines: {'completed': 4}" in r.stderr
    log = (data / "training" / "hybrid" / "log.csv").read_text().splitlines()
    assert len(log) == 1 + 4  # header + one row per iteration
    r = run_cdc("reproduce", "training", "--quick", "--data-dir", data, timeout=120)
    assert r.returncode == 0 and "finished earlier (iteration 3), kept" in r.stderr, r.stderr
    _usage_errors(("--data-dir", ["reproduce", "training", "--quick", "--iterations", "6", "--data-dir", data]),
                  ("--steps", ["reproduce", "training", "--quick", "--steps", "20", "--data-dir", tmp_path / "other"]),
                  ("--iterations", ["reproduce", "training", "--quick", "--iterations", "0",
                                    "--data-dir", tmp_path / "other"]))
    r = run_cdc("reproduce", "service", "--quick", "--seeds", "2", "--steps", "12", "--data-dir", data, timeout=300)
    assert r.returncode == 0, r.stderr
    assert "reproduce/service/default: {'completed': 8}" in r.stderr
    out = tmp_path / "docs" / "results.md"
    r = run_cdc("reproduce", "report", "--data-dir", data, "--out", out, timeout=120)
    assert r.returncode == 0, r.stderr
    text = out.read_text()
    assert "## Training (the paper's Fig. 4b" in text and "| hybrid − hybrid-noeem |" in text
    assert "## Service-mode spot checks" in text
    v = json.loads(out.with_suffix(".json").read_text())
    assert [e["iteration"] for e in v["training"]["curves"]["hybrid"]] == [1, 3]  # every eval_every = 2
    assert set(v["training"]["final"]) == {"local-gru", "local-gru-noil", "hybrid-noeem"}
    sv = {(c["controller"], c["map"]): c for c in v["service"]}
    assert len(sv) == 2 and all(c["seeds"] == 2 and c["steps"] == 2 * 12 for c in sv.values())
    assert all(c["deadline_misses"] >= 0 and isinstance(c["batch_mean"], float) for c in sv.values())
    assert (tmp_path / "docs" / "img" / "results" / "training.png").stat().st_size > 10_000


def test_the_shipped_results_md_is_the_report_of_the_shipped_results_json():
    """The stored sweeps are not shipped; their verdicts are (docs/results.json): the report rebuilt
    from them is docs/results.md byte for byte, so the report's rules stay those that made it."""
    import re
    from pathlib import Path

    from services.experiments.reports import markdown

    root = Path(__file__).resolve().parent.parent / "docs"
    v = json.loads((root / "results.json").read_text())
    meta = v.pop("sweeps")
    md = (root / "results.md").read_text()
    figs = re.findall(r"!\[[^\]]*\]\(([^)]+)\)", md)
    assert len(figs) >= 3 and markdown(v, figs, Path("runs/reproduce"), meta) == md
