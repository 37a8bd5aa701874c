"""Acceptance of the dashboard: a scenario bag with an injected fault (a 10 deg offset on joint 2 from t = 1 s) replays
through the estimator node with the shipped model while the dashboard runs in its own process and headless Chromium
shows its page.  The page's per-joint values are the published ones (within display rounding), joint 2 turns WARN or
ERROR on the page within 1 s of the diagnostic that raised it, the alarm log lists it, and the banner appears once
the estimator is stopped.  Screenshots go to the test's folder; ARMPOSE_DASHBOARD_SCREENSHOT=docs/dashboard.png
also writes the one taken during the fault there (how the README's picture is made)."""
import os
import shutil
import threading
import time
from pathlib import Path

import pytest

from offline.bags.bagrun import Session, shipped_model
from offline.bags.dashboard_child import DashboardChild

ROOT = Path(__file__).resolve().parents[2]
CACHE = ROOT / "data" / "bags" / "test"
FIELDS = {"encoder": "encoder (deg)", "estimate": "estimate (deg)", "discrepancy": "discrepancy (deg)"}
READ_ROWS = """() => Array.from(document.querySelectorAll('#joint-table tbody tr')).map(tr => ({
    joint: tr.dataset.joint, level: tr.dataset.level, stamp: tr.dataset.stamp,
    cells: Object.fromEntries(Array.from(tr.cells).map(td => [td.dataset.field, td.textContent]))}))"""
WATCH_J2 = """() => { window.__raised = null;
    const tr = document.querySelector('#joint-table tr[data-joint="joint_a2"]');
    new MutationObserver(() => { if (window.__raised === null && ['WARN', 'ERROR'].includes(tr.dataset.level))
        window.__raised = Date.now() / 1000; }).observe(tr, {attributes: true}); }"""


def scenario_bag(name: str) -> Path:
    from offline.bags.scenario import cached_bag

    return cached_bag(name, CACHE)


def test_the_dashboard_follows_a_replayed_fault_and_says_when_the_estimator_is_gone(ros_env, chromium, tmp_path):
    if not shipped_model().is_file():
        pytest.skip(f"the shipped model {shipped_model()} is missing")
    bag = scenario_bag("test_offset_j2")
    published, first_raise = {}, []  # (joint, image stamp text) -> values; wall time of the first joint 2 alarm

    def on_diag(arr):
        now = time.time()
        for st in arr.status:
            joint = st.name.rsplit(": ", 1)[-1]
            v = {kv.key: kv.value for kv in st.values}
            if "image stamp (s)" in v:
                published.setdefault((joint, float(v["image stamp (s)"]) if v["image stamp (s)"] != "nan" else None),
                                     []).append(v)
            if joint == "joint_a2" and st.level[0] in (1, 2) and not first_raise:
                first_raise.append(now)

    page = chromium.new_page(viewport={"width": 1400, "height": 1250})
    from offline.bags.scenario import read_ground_truth

    with DashboardChild(port=0, domain_id=int(ros_env["ROS_DOMAIN_ID"]),
                        params={"estimator_timeout_s": 2.0,
                                "image_topic": read_ground_truth(bag)["topics"]["image"]}) as dash:
        s = Session(bag, None, estimator="model", params={"diagnostics_period_s": 0.25}, on_diagnostics=on_diag)
        with s:
            page.goto(dash.url)
            page.locator("#joint-table tbody tr").nth(5).wait_for(timeout=30_000)
            page.evaluate(WATCH_J2)
            assert "gone" not in page.text_content("#banner")  # before the replay: 'no image received yet'
            player = threading.Thread(target=s.play, kwargs={"settle_s": 0.5}, daemon=True)
            player.start()
            readings, banners, shot = [], [], None
            while player.is_alive():
                page.wait_for_timeout(200)
                readings.append(page.evaluate(READ_ROWS))
                banners.append(page.text_content("#banner") if page.is_visible("#banner") else "")
                if shot is None and page.evaluate("window.__raised") is not None:
                    page.wait_for_timeout(800)  # the chart and the log drawn
                    shot = tmp_path / "dashboard.png"
                    page.screenshot(path=str(shot), full_page=True)
            player.join()
            frames = int(page.evaluate("document.body.dataset.frames || '0'"))
            drawn = page.evaluate("document.getElementById('live-overlay').dataset.drawn || '0'")
            page_raised = page.evaluate("window.__raised")
            alarms = page.evaluate("""() => Array.from(document.querySelectorAll('#alarm-table tbody tr'))
                .map(tr => [tr.dataset.joint, tr.dataset.level, tr.cells[4].textContent])""")
        # the estimator node is destroyed: its publisher leaves the graph
        page.wait_for_selector("#banner:not([hidden])", timeout=10_000)
        banner = page.text_content("#banner")
        page.screenshot(path=str(tmp_path / "dashboard_gone.png"), full_page=True)
    page.close()

    # 1. the values on the page are those of the published status of the same image, within display rounding
    compared = 0
    for rows in readings:
        for r in rows:
            if not r["stamp"]:
                continue
            pub = published.get((r["joint"], float(r["stamp"])))
            assert pub, f"the page shows {r['joint']} at image stamp {r['stamp']}, which no status carried"

            def matches(v, r=r):
                for f, key in FIELDS.items():
                    shown = r["cells"][f]
                    if v[key] == "nan":
                        if shown != "\u2013":
                            return False
                    elif abs(float(shown) - float(v[key])) > 0.005 + 1e-9:
                        return False
                return True
            assert any(matches(v) for v in pub), (r, pub)
            compared += 1
    assert compared >= 6 * 3, (compared, readings[-1:])
    # 2. joint 2 raised on the page within 1 s of the diagnostic that raised it
    assert first_raise, "the estimator never raised joint_a2"
    assert page_raised is not None, "the page never showed joint_a2 at WARN or ERROR"
    assert -0.05 <= page_raised - first_raise[0] <= 1.0, page_raised - first_raise[0]
    # 3. the alarm log lists it, with a duration
    j2 = [a for a in alarms if a[0] == "joint_a2"]
    assert j2 and j2[-1][1] in ("WARN", "ERROR") and float(j2[-1][2].split()[0]) > 0, alarms
    # 4. the live view had frames; 5. the banner says the estimator is gone
    assert frames >= 3, frames
    assert drawn == "2", drawn  # both skeletons drawn by the page on the camera's image
    assert "" in banners, banners  # while the bag played, nothing to say
    assert "gone" in banner and "armpose_estimator" in banner, banner
    assert shot is not None and shot.stat().st_size > 10_000
    target = os.environ.get("ARMPOSE_DASHBOARD_SCREENSHOT")
    if target:
        shutil.copy(shot, ROOT / target)
