"""The page in a real browser (headless Chromium), fed by the ROS-free core: what a message contains is shown as
text, never run as markup; a joint that cannot be checked is not shown as OK; the values carry their units."""
import time

import pytest

from armpose_ros.dashboard.server import DashboardServer
from armpose_ros.dashboard.state import DashboardState, Status

EVIL_JOINT = '<script>window.__xss = "joint"</script><img src=x onerror="window.__xss=\'img\'">'
EVIL_MESSAGE = '<script>window.__xss = "message"</script><b id="injected">bold</b>'


@pytest.fixture
def served():
    state = DashboardState("armpose_estimator")
    s = DashboardServer(state, port=0)
    s.start()
    yield s
    s.stop()


def test_markup_in_a_joint_name_or_a_message_shows_as_text(served, chromium):
    pipe = Status.of("armpose_estimator: pipeline", 1, EVIL_MESSAGE, values={"state": "input_problem",
                                                                            f"problem: {EVIL_JOINT}": EVIL_MESSAGE})
    joint = Status.of(f"armpose_estimator: {EVIL_JOINT}", bytes([2]), EVIL_MESSAGE,
                      values={"check": "warn_and_error", "discrepancy (deg)": "50.000"})
    served.state.update([joint, pipe], time.time())
    page = chromium.new_page()
    errors = []
    page.on("pageerror", lambda e: errors.append(str(e)))
    try:
        page.goto(served.url)
        row = page.locator("#joint-table tbody tr").first
        row.wait_for(timeout=10_000)
        assert row.locator('td[data-field="joint"]').text_content() == EVIL_JOINT
        assert EVIL_MESSAGE in row.locator('td[data-field="status"]').text_content()
        assert EVIL_MESSAGE == page.text_content("#pipeline-message")
        page.locator("#alarm-table tbody tr").first.wait_for(timeout=5_000)
        assert EVIL_JOINT in page.text_content("#alarm-table")
        assert EVIL_JOINT in page.text_content("#charts")  # the chart's title
        assert page.evaluate("window.__xss") is None  # no script ran, no onerror fired
        assert page.locator("#injected").count() == 0  # no element made from a message
        assert page.locator("script").count() == 2  # the page's own two
        assert not errors, errors
    finally:
        page.close()


def test_a_joint_that_cannot_be_checked_is_shown_so_and_figures_carry_units(served, chromium):
    values = {"check": "low_confidence", "encoder (deg)": "12.345", "estimate (deg)": "100.000",
              "discrepancy (deg)": "87.655", "warn threshold (deg)": "160.000", "error threshold (deg)": "180.000",
              "confidence": "0.123", "checked at WARN, last 10 s (%)": "4.0", "checked at ERROR, last 10 s (%)": "9.0"}
    served.state.update([Status.of("armpose_estimator: joint_a5", 0, "cannot be checked now (low confidence)",
                                   values=values)], time.time())
    page = chromium.new_page()
    try:
        page.goto(served.url)
        row = page.locator('#joint-table tr[data-joint="joint_a5"]')
        row.wait_for(timeout=10_000)
        assert row.get_attribute("data-level") == "UNCHECKED"
        level = row.locator('td[data-field="level"]').text_content()
        assert level == "NOT CHECKED" and "OK" not in level
        cell = {f: row.locator(f'td[data-field="{f}"]').text_content() for f in
                ("encoder", "estimate", "discrepancy", "thresholds", "confidence", "coverage")}
        assert cell == {"encoder": "12.35", "estimate": "100.00", "discrepancy": "87.66", "thresholds": "160.0 / 180.0",
                        "confidence": "12.3", "coverage": "4 / 9"}
        headers = page.locator("#joint-table thead th").all_text_contents()
        assert {"encoder (deg)", "camera (deg)", "discrepancy (deg)", "WARN / ERROR (deg)", "confidence (%)",
                "coverage WARN / ERROR (%)"} <= set(headers)
        assert "waiting" not in (page.text_content("#banner") or "")
    finally:
        page.close()
