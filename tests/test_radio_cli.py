"""``cdc radio link`` / ``cdc radio map`` and the radio benchmark."""
from __future__ import annotations

import json
from pathlib import Path

import pytest

from services.cli import main
from services.experiments.radio_bench import bench_field, bench_schedulers
from services.mapf.maps import resolve_map
from services.radio.fbl import db_to_linear, fbl_loss
from services.radio.messages import ul_bits

SHARED_MAPS = Path(__file__).resolve().parents[2] / "shared" / "maps"
KEYS = {"distance_m", "los", "f0_ghz", "path_loss_db", "snr_db", "capacity", "dispersion", "channel_uses", "bits",
        "rate", "p_loss", "p_success"}


def cli_json(capsys, *argv):
    rc = main(list(argv))
    out = capsys.readouterr().out
    assert rc == 0
    return json.loads(out)


def test_link_json(capsys):
    r = cli_json(capsys, "radio", "link", "--distance", "10", "--bits", "1000", "--rbs", "1", "--json")
    assert KEYS <= set(r)
    assert r["los"] is True and r["f0_ghz"] == 3.5
    assert r["path_loss_db"] == pytest.approx(60.58, abs=0.01)
    assert r["channel_uses"] == 1080 and r["bits"] == 1000 and r["rate"] == pytest.approx(1000 / 1080)
    assert r["p_loss"] == pytest.approx(float(fbl_loss(db_to_linear(r["snr_db"]), 1000, 1080)), abs=1e-12)
    assert r["p_success"] == pytest.approx(1 - r["p_loss"])


def test_link_nlos_rbs_and_default_bits(capsys):
    a = cli_json(capsys, "radio", "link", "--distance", "30", "--nlos", "--peers", "2", "--json")
    b = cli_json(capsys, "radio", "link", "--distance", "30", "--nlos", "--peers", "2", "--rbs", "3", "--json")
    assert a["los"] is False and a["bits"] == ul_bits(2)
    assert b["channel_uses"] == 3 * a["channel_uses"] and b["p_loss"] <= a["p_loss"]
    lt = cli_json(capsys, "radio", "link", "--distance", "30", "--nlos", "--peers", "2", "--log-term", "--json")
    assert lt["p_loss"] <= a["p_loss"]
    u = cli_json(capsys, "radio", "link", "--distance", "100", "--preset", "umi-street-canyon", "--json")
    assert u["path_loss_db"] == pytest.approx(85.28, abs=0.01)


@pytest.mark.parametrize("argv,field", [
    (["--distance", "-1"], "--distance"), (["--distance", "0"], "--distance"),
    (["--distance", "5", "--rbs", "-1"], "--rbs"), (["--distance", "5", "--eta", "1.5"], "eta"),
    (["--distance", "5", "--b-rb-hz", "0"], "b_rb_hz"), (["--distance", "5", "--t-slot-s", "0"], "t_slot_s"),
    (["--distance", "5", "--bits", "-3"], "--bits"),
])
def test_link_bad_input(capsys, argv, field):
    assert main(["radio", "link", *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith(f"cdc: error: {field}") and "\n" not in err and "nan" not in err.lower()


def test_map_json_and_png(capsys, tmp_path):
    out = tmp_path / "radio.png"
    r = cli_json(capsys, "radio", "map", "--map", "gen:random:16x20:0.2:seed=1", "--out", str(out), "--json")
    g = resolve_map("gen:random:16x20:0.2:seed=1")
    assert out.is_file() and out.stat().st_size > 1000
    assert r["shape"] == [16, 20] and len(r["cells"]) == g.num_free
    c = r["cells"][0]
    assert set(c) == {"row", "col", "los", "snr_db", "p_success"}
    assert all(0 <= c["p_success"] <= 1 for c in r["cells"])
    s = r["summary"]["p_success"]
    assert sum(s["histogram_0.1"]) == g.num_free and 0 <= s["min"] <= s["median"] <= s["max"] <= 1


def test_map_bad_ap(capsys):
    assert main(["radio", "map", "--map", "gen:empty:8x8", "--ap", "20,1", "--json"]) == 2
    assert capsys.readouterr().err.startswith("cdc: error: ap:")
    assert main(["radio", "map", "--map", "no-such-map-xyz", "--json"]) == 2


def test_map_den312d(capsys, tmp_path):
    if not (SHARED_MAPS / "den312d.map").is_file():
        pytest.skip(f"benchmark maps not found in {SHARED_MAPS}")
    out = tmp_path / "den.png"
    rc = main(["radio", "map", "--map", "den312d", "--maps-dir", str(SHARED_MAPS), "--out", str(out)])
    assert rc == 0 and out.is_file()
    assert "den312d" in capsys.readouterr().out


def test_bench_radio_smoke(capsys):
    g = resolve_map("gen:random:24x24:0.2:seed=1")
    rows = bench_schedulers(g, agents=32, steps=5, rchs=(0.5,))
    assert {r["scheduler"] for r in rows} == {"topk-snr", "submodular-ul", "submodular-ul-paper", "round-robin", "random-k"}
    assert all(r["median_ms"] > 0 and r["p99_ms"] >= r["median_ms"] for r in rows)
    f = bench_field(g, builds=2)
    assert f["bench"] == "snr_field" and f["median_ms"] > 0 and f["target_ms"] == 500  # the target is the bench's
    from services.cli import build_parser

    a = build_parser().parse_args(["bench", "radio", "--json", "--steps", "3"])
    assert a.json and a.steps == 3 and callable(a.func)
