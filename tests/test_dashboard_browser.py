"""The dashboard in a real browser: headless Chromium driven by Playwright loads the page served by
a real control plane, starts an experiment from the form, watches the live grid update (agents
coloured by their cloud link) and sees the finished run's plot and a sweep's plot."""
from __future__ import annotations

import shutil
import time
from pathlib import Path

import httpx
import pytest

from services.control_plane.serverproc import ServerProcess

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
pytestmark = pytest.mark.slow  # a real browser and real experiments
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]
BLUE, ORANGE, GRAY = (0x25, 0x63, 0xEB), (0xF9, 0x73, 0x16), (0x6B, 0x72, 0x80)

COUNT_COLOURS = """() => {
  const c = document.querySelector('#grid');
  const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
  const want = {blue: [0x25, 0x63, 0xeb], orange: [0xf9, 0x73, 0x16], gray: [0x6b, 0x72, 0x80]};
  const out = {blue: 0, orange: 0, gray: 0};
  for (let i = 0; i < d.length; i += 4)
    for (const [k, v] of Object.entries(want))
      if (Math.abs(d[i] - v[0]) < 6 && Math.abs(d[i + 1] - v[1]) < 6 && Math.abs(d[i + 2] - v[2]) < 6) out[k]++;
  return out;
}"""


@pytest.fixture(scope="module")
def server(tmp_path_factory):
    d = tmp_path_factory.mktemp("cpb")
    srv = ServerProcess(d / "runs", max_parallel=1).start()
    yield srv
    srv.stop()


@pytest.fixture(scope="module")
def page(tmp_path_factory):
    if not Path(CHROMIUM).exists():
        pytest.skip("Chromium is not installed (apt-get install -y chromium chromium-driver)")
    sync_api = pytest.importorskip("playwright.sync_api")
    profile = tmp_path_factory.mktemp("chromium-profile")
    with sync_api.sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(str(profile), executable_path=CHROMIUM, headless=True, args=ARGS,
                                                   timeout=60_000)
        pg = ctx.new_page()
        pg.set_default_timeout(60_000)
        errors: list[str] = []
        pg.on("pageerror", lambda e: errors.append(str(e)))
        pg.js_errors = errors  # type: ignore[attr-defined]
        yield pg
        ctx.close()


def test_dashboard_runs_an_experiment_live(server, page):
    from services.runner.controllers import CONTROLLERS

    cloud = next((c for c in ("reserve-astar", "odrm-astar", "pibt") if c in CONTROLLERS), None)
    controller = cloud or "local-astar"
    page.goto(server.url + "/")
    assert page.title() == "CDC-MAPF control plane"
    page.wait_for_selector(f"#f-controller option[value='{controller}'], #f-controller option:text-is('{controller}')",
                           state="attached")
    page.fill("#f-map", "gen:random:24x24:0.1:seed=4")
    page.fill("#f-agents", "24")
    page.fill("#f-steps", "600" if cloud else "6000")
    page.fill("#f-rch", "0.5")
    page.select_option("#f-controller", controller)
    page.click("#submit")
    page.wait_for_function("document.querySelector('#submit-msg').textContent.startsWith('submitted')")
    eid = page.text_content("#submit-msg").split()[-1]
    assert eid.startswith("e")

    # the live grid updates: frames arrive and t grows while the run is going
    page.wait_for_function("Number(document.querySelector('#grid').dataset.t) > 0")
    t1 = int(page.get_attribute("#grid", "data-t"))
    page.wait_for_function(f"Number(document.querySelector('#grid').dataset.t) > {t1}")
    t2 = int(page.get_attribute("#grid", "data-t"))
    assert t2 > t1
    colours = page.evaluate(COUNT_COLOURS)
    if cloud:
        # agents with a cloud link this step are blue, the others orange (r_ch = 0.5: both kinds)
        assert colours["blue"] > 0 and colours["orange"] > 0, colours
    else:
        assert colours["gray"] > 0, colours
    assert page.text_content("#live-id") == eid

    # the run finishes; the result plot is shown and loads
    page.wait_for_function("document.querySelector('#live-status').textContent === 'completed'", timeout=120_000)
    page.wait_for_function("(() => { const i = document.querySelector('#result-plot');"
                           " return !document.querySelector('#result').hidden && i.complete && i.naturalWidth > 0; })()")
    assert page.get_attribute("#metrics-link", "href") == f"/experiments/{eid}/metrics"
    # the experiments table lists it as completed
    page.wait_for_selector(f"#experiments tr[data-id='{eid}'] .status.completed")
    with httpx.Client(base_url=server.url) as c:
        e = c.get(f"/experiments/{eid}").json()
    assert e["status"] == "completed" and e["config"]["controller"] == controller
    assert int(page.text_content("#live-tnct")) == e["tnct"] > 0  # the live view shows the run's final TNCT
    assert int(page.get_attribute("#grid", "data-frames")) >= 2
    assert not page.js_errors, page.js_errors


def test_dashboard_shows_a_sweep_plot(server, page):
    with httpx.Client(base_url=server.url, timeout=30) as c:
        s = c.post("/sweeps", json={"name": "browser", "grid": {"rch": [0.5, 1.0], "seed": [0, 1]},
                                    "base": {"map": "gen:random:12x12:0.1", "agents": 4, "steps": 6}}).json()
        sid = s["id"]
        deadline = time.monotonic() + 90
        while c.get(f"/sweeps/{sid}").json()["status"] != "completed":
            assert time.monotonic() < deadline, "sweep did not complete"
            time.sleep(0.3)
    page.goto(server.url + "/")
    page.wait_for_selector(f"#sweeps tr[data-sweep='{sid}'] .status.completed", timeout=30_000)
    page.click(f"#sweeps tr[data-sweep='{sid}'] td:first-child")
    page.wait_for_function("(() => { const i = document.querySelector('#sweep-plot');"
                           " return !document.querySelector('#sweep-card').hidden && i.complete && i.naturalWidth > 0;"
                           " })()")
    assert page.locator("#sweep-cells tbody tr").count() == 2
    assert not page.js_errors, page.js_errors
