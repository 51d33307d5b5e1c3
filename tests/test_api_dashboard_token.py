"""The dashboard against a control plane with a token, in headless Chromium: it asks for the token
once, keeps it for the tab (sessionStorage, never localStorage), and then lists experiments, follows
the live stream (fetched with the Authorization header: EventSource cannot send one) and loads the
result plot, all of which answer 401 without the token."""
from __future__ import annotations

import shutil
import time
from pathlib import Path

import httpx
import pytest

from services.control_plane.serverproc import ServerProcess

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]
TOKEN = "dash-s3cret"

pytestmark = [pytest.mark.timeout(180)]


def test_dashboard_asks_for_the_token_once(tmp_path):
    if not Path(CHROMIUM).exists():
        pytest.skip("Chromium is not installed (apt-get install -y chromium chromium-driver)")
    sync_api = pytest.importorskip("playwright.sync_api")
    with ServerProcess(tmp_path / "runs", max_parallel=1, token=TOKEN) as srv:
        auth = {"Authorization": f"Bearer {TOKEN}"}
        with httpx.Client(base_url=srv.url, timeout=30, headers=auth) as c:
            eid = c.post("/experiments", json={"map": "gen:random:16x16:0.1:seed=2", "agents": 6, "steps": 40,
                                               "seed": 1}).json()["id"]
            deadline = time.monotonic() + 60
            while (e := c.get(f"/experiments/{eid}").json())["status"] != "completed":
                assert time.monotonic() < deadline, e
                time.sleep(0.2)
        assert httpx.get(f"{srv.url}/experiments/{eid}/plot.png").status_code == 401
        with sync_api.sync_playwright() as p:
            browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=ARGS, timeout=60_000)
            try:
                page = browser.new_page()
                page.set_default_timeout(60_000)
                errors: list[str] = []
                page.on("pageerror", lambda err: errors.append(str(err)))
                page.goto(srv.url + "/")
                # no token yet: the box asks for it, and the list stays empty
                page.wait_for_selector("#token-box", state="visible")
                assert page.locator(f"#experiments tr[data-id='{eid}']").count() == 0
                page.fill("#token", TOKEN)
                page.click("#token-save")
                assert page.is_hidden("#token-box")
                page.wait_for_selector(f"#experiments tr[data-id='{eid}'] .status.completed")
                assert page.evaluate("sessionStorage.getItem('cdc_token')") == TOKEN
                assert page.evaluate("localStorage.getItem('cdc_token')") is None
                # the live view: the stream's frames and the result plot come through with the token
                page.click(f"#experiments tr[data-id='{eid}'] td:first-child")
                page.wait_for_function("document.querySelector('#live-status').textContent === 'completed'")
                page.wait_for_function("(() => { const i = document.querySelector('#result-plot');"
                                       " return !document.querySelector('#result').hidden && i.complete"
                                       " && i.naturalWidth > 0; })()")
                assert int(page.text_content("#live-tnct")) == e["tnct"]
                assert page.get_attribute("#grid", "data-t") == "40"
                # a reload of the tab keeps the token (no second question)
                page.reload()
                page.wait_for_selector(f"#experiments tr[data-id='{eid}']")
                assert page.is_hidden("#token-box")
                assert not errors, errors
            finally:
                browser.close()
