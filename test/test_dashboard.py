"""The dashboard without a browser: the core's reading of the diagnostics (key-values, never messages), the alarm
log and the history; the web server's security (loopback unless a token, 401 without it, read-only) and assets;
the rclpy node end to end over HTTP and its WebSocket (live view as JPEG)."""
import asyncio
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from armpose_ros.dashboard.server import STATIC, BindError, DashboardServer, check_bind
from armpose_ros.dashboard.state import AlarmLog, DashboardState, History, Status, joint_view, level_of

ROOT = Path(__file__).resolve().parent.parent
E = "armpose_estimator: "


def run_async(coro):
    """``asyncio.run`` in a thread of its own: the session's Playwright (the browser tests' sync API) keeps an event
    loop running in the main thread, where ``asyncio.run`` refuses to start another."""
    import concurrent.futures

    with concurrent.futures.ThreadPoolExecutor(1) as ex:
        return ex.submit(asyncio.run, coro).result()


def joint_status(name="joint_a2", level=0, check="warn_and_error", disc="1.250", message="encoder agrees", **extra):
    values = {"check": check, "encoder (deg)": "10.000", "estimate (deg)": "11.250", "discrepancy (deg)": disc,
              "warn threshold (deg)": "30.000", "error threshold (deg)": "40.000", "confidence": "0.995",
              "min confidence": "0.990", "checked at WARN, last 10 s (%)": "87.5",
              "checked at ERROR, last 10 s (%)": "100.0", "held": "false", "image stamp (s)": "12.500000", **extra}
    return Status.of(E + name, bytes([level]), message, "hw", values)


# --- the core --------------------------------------------------------------------------------------
def test_levels_are_read_from_the_message_byte():
    assert [level_of(bytes([k])) for k in range(4)] == [0, 1, 2, 3]
    assert level_of(2) == 2 and level_of("warn") == 1


def test_a_joint_view_takes_its_figures_from_the_key_values():
    v = joint_view("joint_a2", joint_status())
    assert (v["encoder_deg"], v["estimate_deg"], v["discrepancy_deg"]) == (10.0, 11.25, 1.25)
    assert (v["warn_deg"], v["error_deg"]) == (30.0, 40.0)
    assert v["confidence_pct"] == pytest.approx(99.5) and v["min_confidence_pct"] == pytest.approx(99.0)
    assert (v["coverage_warn_pct"], v["coverage_error_pct"]) == (87.5, 100.0)
    assert v["display"] == "OK" and v["image_stamp_s"] == 12.5
    assert joint_view("j", joint_status(disc="nan"))["discrepancy_deg"] is None


@pytest.mark.parametrize("check", ["low_confidence", "no_encoder", "stale", ""])
def test_a_joint_the_camera_did_not_compare_is_never_shown_as_ok(check):
    # the message says nothing of it: the check key decides
    v = joint_view("joint_a5", joint_status(check=check, message="encoder agrees with the camera"))
    assert v["level"] == "OK" and v["display"] == "UNCHECKED"
    assert "cannot be checked" in v["note"] or "not compared" in v["note"]


def test_a_held_alarm_stays_at_its_level_and_says_it_is_held():
    v = joint_view("joint_a2", joint_status(level=2, check="low_confidence", held="true"))
    assert v["display"] == "ERROR" and "held" in v["note"]


def test_the_alarm_log_keeps_one_entry_per_alarm_with_its_peak_and_duration():
    log = AlarmLog()
    log.update("joint_a2", "OK", "fine", 9.0)
    log.update("joint_a2", "WARN", "w", 10.0)
    log.update("joint_a2", "ERROR", "e", 11.0)
    log.update("joint_a2", "WARN", "w again", 12.0)  # lower again: the same alarm, its peak kept
    active = log.entries(13.0)[0]
    assert active["active"] and active["duration_s"] == pytest.approx(3.0) and active["level"] == "ERROR"
    log.update("joint_a2", "OK", "fine", 14.0)
    log.update("joint_a1", "WARN", "other", 15.0)
    e = log.entries(20.0)
    assert [a["joint"] for a in e] == ["joint_a1", "joint_a2"]  # newest first
    done = e[1]
    assert not done["active"] and done["duration_s"] == pytest.approx(4.0) and done["message"] == "e"
    assert done["end_reason"] == "cleared"
    log.update("joint_a1", "STALE", "no images", 16.0)
    assert log.entries(20.0)[0]["end_reason"].startswith("stale")


def test_the_alarm_log_drops_the_oldest_beyond_its_size():
    log = AlarmLog(size=3)
    for k in range(5):
        log.update("j", "WARN", f"w{k}", 2 * k)
        log.update("j", "OK", "", 2 * k + 1)
    assert [a["message"] for a in log.entries(20)] == ["w4", "w3", "w2"]


def test_the_history_keeps_its_window_and_the_absolute_discrepancy():
    h = History(seconds=10.0)
    for t in range(30):
        h.add("j", float(t), -2.0 if t == 29 else 1.0, 30.0, 40.0)
    w = h.window(60.0, 29.0)["j"]
    assert w[0][0] == 19.0 and len(w) == 11 and w[-1] == (29.0, 2.0, 30.0, 40.0)
    assert len(h.window(3.0, 29.0)["j"]) == 4


def test_the_state_ignores_other_nodes_and_says_when_the_estimator_is_gone():
    st = DashboardState(estimator_timeout_s=3.0)
    assert "waiting for the estimator" in st.banner(0.0)
    assert not st.update([Status.of("other_node: joint_a2", 2, "x")], 1.0)
    pipe = Status.of(E + "pipeline", 0, "running at 30.0 Hz", values={"state": "running", "image rate (Hz)": "30.00"})
    assert st.update([joint_status(level=1), pipe], 1.0)
    snap = st.snapshot(2.0)
    assert snap["banner"] == "" and not snap["estimator_gone"]
    assert snap["pipeline"]["image_rate_hz"] == 30.0 and snap["alarms"][0]["joint"] == "joint_a2"
    later = st.snapshot(4.5)
    assert later["estimator_gone"] and "gone" in later["banner"] and "3.5 s" in later["banner"]
    assert not later["alarms"][0]["active"] and later["alarms"][0]["end_reason"] == "estimator gone"
    st.update([joint_status(), pipe], 5.0)
    st.set_estimator_present(False)  # the graph says its publisher left: at once, before the timeout
    assert st.snapshot(5.1)["estimator_gone"]
    st.set_estimator_present(True)
    stopped = Status.of(E + "pipeline", 3, "no images on /image for 3.0 s", values={"state": "no_images"})
    st.update([stopped], 6.0)
    assert "not estimating" in st.snapshot(6.1)["banner"]


# --- the server ------------------------------------------------------------------------------------
@pytest.mark.parametrize("host", ["0.0.0.0", "192.0.2.7", "::", "example.org"])
def test_a_non_loopback_address_without_a_token_is_refused(host):
    with pytest.raises(BindError, match="not a loopback address, and no token is set"):
        check_bind(host, "")
    with pytest.raises(BindError, match="at least 16"):
        check_bind(host, "short")
    check_bind(host, "x" * 16)
    for loop in ("127.0.0.1", "127.0.0.2", "::1", "localhost"):
        check_bind(loop, "")


def _get(url, **headers):
    import urllib.error
    import urllib.request

    req = urllib.request.Request(url, headers=headers)
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, r.read(), dict(r.headers)
    except urllib.error.HTTPError as e:
        return e.code, e.read(), dict(e.headers)


@pytest.fixture
def server():
    made = []

    def make(**kw):
        s = DashboardServer(DashboardState(), port=0, **kw)
        s.start()
        made.append(s)
        return s
    yield make
    for s in made:
        s.stop()


def test_with_a_token_a_request_without_it_gets_401(server):
    token = "t0ken-for-the-test-0123"
    s = server(host="0.0.0.0", token=token)  # any address: served, but only with the token
    base = f"http://127.0.0.1:{s.port}"
    for path in ("/", "/api/state", "/api/history?seconds=60", "/static/dashboard.js", "/ws"):
        code, body, _ = _get(base + path)
        assert code == 401, path
        assert _get(base + path + ("&" if "?" in path else "?") + "token=wrong-token-0000000")[0] == 401
    code, body, headers = _get(f"{base}/?token={token}")
    assert code == 200 and b"armpose" in body and "armpose_dashboard_token" in headers.get("Set-Cookie", "")
    assert _get(base + "/api/state", Authorization=f"Bearer {token}")[0] == 200
    assert _get(base + "/static/dashboard.js", Cookie=f"armpose_dashboard_token={token}")[0] == 200


def test_the_page_and_its_vendored_assets_are_served_from_the_package_and_nothing_writes(server):
    s = server()
    base = f"http://127.0.0.1:{s.port}"
    code, body, headers = _get(base + "/")
    assert code == 200 and "script-src 'self'" in headers["Content-Security-Policy"]
    assert b"http" not in body.replace(b'http-equiv', b"")  # no asset from another origin
    for rel in ("vendor/uplot/uPlot.iife.min.js", "vendor/uplot/uPlot.min.css", "dashboard.js", "dashboard.css"):
        code, body, _ = _get(f"{base}/static/{rel}")
        assert code == 200 and body == (STATIC / rel).read_bytes(), rel
    assert (STATIC / "vendor" / "uplot" / "LICENSE").read_text().startswith("The MIT License")
    assert "1.6.32" in (STATIC / "vendor" / "uplot" / "VERSION").read_text()
    import urllib.request
    for method in ("POST", "PUT", "DELETE"):
        req = urllib.request.Request(base + "/api/state", data=b"{}", method=method)
        with pytest.raises(Exception) as e:
            urllib.request.urlopen(req, timeout=10)
        assert getattr(e.value, "code", None) == 405, method
    assert _get(base + "/api/history?seconds=-1")[0] == 400


def test_the_websocket_pushes_history_state_and_at_most_max_fps_frames(server):
    import aiohttp

    s = server(max_fps=5.0)
    s.state.update([joint_status(level=1)], time.time())

    async def client():
        got = {"text": [], "frames": []}
        async with aiohttp.ClientSession() as cs, cs.ws_connect(f"http://127.0.0.1:{s.port}/ws") as ws:
            t_end = time.monotonic() + 2.0
            pusher = threading.Thread(target=lambda: [(s.push_frame(b"\xff\xd8jpeg%d" % k), time.sleep(0.01))
                                                      for k in range(150)])
            pusher.start()
            s.notify()
            while time.monotonic() < t_end:
                try:
                    m = await ws.receive(timeout=t_end - time.monotonic())
                except TimeoutError:
                    break
                (got["frames"] if m.type == aiohttp.WSMsgType.BINARY else got["text"]).append(m.data)
            pusher.join()
        return got

    got = run_async(client())
    import json
    kinds = [json.loads(t)["type"] for t in got["text"]]
    assert kinds[:2] == ["history", "state"] and kinds.count("state") >= 2
    assert json.loads(got["text"][1])["joints"][0]["display"] == "WARN"
    assert 3 <= len(got["frames"]) <= 12, len(got["frames"])  # 2 s at <= 5 fps (100 frames offered a second)
    assert all(f.startswith(b"\xff\xd8") for f in got["frames"])


# --- the node --------------------------------------------------------------------------------------
def test_the_node_refuses_a_non_loopback_host_without_a_token_at_start_up(ros_env):
    env = dict(os.environ, **ros_env)
    env.pop("ARMPOSE_DASHBOARD_TOKEN", None)
    r = subprocess.run([sys.executable, "-m", "armpose_ros.ros.dashboard_node", "--ros-args", "-p", "host:=0.0.0.0",
                        "-p", "port:=0"], cwd=ROOT, env=env, capture_output=True, text=True, timeout=60)
    assert r.returncode == 2, r.stdout + r.stderr
    assert "cannot start: refusing to serve the dashboard on 0.0.0.0" in r.stderr and "token" in r.stderr
    assert "Traceback" not in r.stderr


def test_the_node_shows_the_estimators_diagnostics_and_live_view(ros_env):
    import aiohttp
    import cv2
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import Image, JointState

    from armpose_ros.image_decode import byte_array
    from armpose_ros.ros.dashboard_node import DashboardNode

    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=int(ros_env["ROS_DOMAIN_ID"]))
    node = DashboardNode(context=ctx, parameter_overrides=[Parameter("port", value=0),
                                                           Parameter("estimator_name", value="fake_estimator")])
    fake = rclpy.create_node("fake_estimator", context=ctx)
    dpub = fake.create_publisher(DiagnosticArray, "/diagnostics", 10)
    ipub = fake.create_publisher(Image, "/image", 1)
    epub = fake.create_publisher(JointState, "/armpose_estimator/joint_states", 10)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    ex.add_node(fake)
    th = threading.Thread(target=ex.spin, daemon=True)
    th.start()
    img = Image(height=480, width=640, encoding="rgb8", step=640 * 3)
    img.data = byte_array(np.full((480, 640, 3), 200, np.uint8))
    est = JointState(name=[f"joint_a{i}" for i in range(1, 7)], position=[0.0, -1.57, 1.57, 0.0, 0.5, 0.0])

    def publish(level):
        arr = DiagnosticArray()
        arr.status = [DiagnosticStatus(name="fake_estimator: joint_a3", level=bytes([level]), message="m",
                                       values=[KeyValue(key="check", value="warn_and_error"),
                                               KeyValue(key="discrepancy (deg)", value="-42.500")]),
                      DiagnosticStatus(name="someone_else: joint_a3", level=bytes([0]), message="not ours")]
        dpub.publish(arr)

    async def watch():
        async with aiohttp.ClientSession() as cs, cs.ws_connect(f"http://127.0.0.1:{node.server.port}/ws") as ws:
            import json
            seen, frames, overlay, t_end = None, 0, None, time.monotonic() + 15
            k = 0
            while time.monotonic() < t_end and (seen is None or frames == 0):
                publish(2)
                k += 1
                img.header.stamp.sec = est.header.stamp.sec = k  # the estimate of that image
                ipub.publish(img)
                time.sleep(0.02)
                epub.publish(est)
                try:
                    m = await ws.receive(timeout=0.3)
                except TimeoutError:
                    continue
                if m.type == aiohttp.WSMsgType.BINARY:
                    assert overlay is not None and overlay["type"] == "overlay"  # sent just before its frame
                    frames += 1
                    assert m.data[:2] == b"\xff\xd8"  # JPEG
                    shape = cv2.imdecode(np.frombuffer(m.data, np.uint8), cv2.IMREAD_COLOR).shape
                    assert shape[:2] == (240, 320), shape  # live_view_scale 0.5 of the 640x480 image
                else:
                    d = json.loads(m.data)
                    if d["type"] == "state" and d["joints"]:
                        seen = d
                    if d["type"] == "overlay":
                        overlay = d
            return seen, frames, overlay

    try:
        seen, frames, overlay = run_async(watch())
    finally:
        ex.shutdown()
        th.join(timeout=5)
        node.destroy_node()
        fake.destroy_node()
        rclpy.shutdown(context=ctx)
    assert seen is not None, "no state with the fake estimator's joint"
    assert [j["joint"] for j in seen["joints"]] == ["joint_a3"]
    assert seen["joints"][0]["display"] == "ERROR" and seen["joints"][0]["discrepancy_deg"] == -42.5
    assert frames >= 1 and node.frames_encoded >= 1
    # the estimate's skeleton, projected by the dashboard (the camera's 640x480 pixels at live_view_scale 0.5)
    assert overlay["width"] == 320 and overlay["estimate"] is not None and len(overlay["edges"]) >= 6
    pts = np.array([p for p in overlay["estimate"] if p is not None])
    assert len(pts) >= 6 and ((pts >= 0) & (pts < 320)).all() and np.ptp(pts[:, 1]) > 20  # the arm, upright


def test_the_node_module_runs_from_the_source_tree_and_exits_on_sigint(ros_env):
    env = dict(os.environ, **ros_env, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "armpose_ros.ros.dashboard_node", "--ros-args", "-p", "port:=0"],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        line = ""
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline and "armpose dashboard: http://127.0.0.1:" not in line:
            line = proc.stdout.readline()
            if not line:
                break
        assert "armpose dashboard: http://127.0.0.1:" in line, line
        url = line.split(": ", 1)[1].strip()
        assert _get(url)[0] == 200
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=15)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0 and "Traceback" not in out, out


def test_colcon_installs_the_dashboard_executable_and_its_assets(colcon_install, ros_env):
    prefix = colcon_install / "armpose_ros"
    exe = prefix / "lib" / "armpose_ros" / "dashboard"  # where `ros2 run armpose_ros dashboard` looks
    assert exe.is_file() and os.access(exe, os.X_OK)
    site = next((prefix / "lib").glob("python3*/site-packages"))
    static = site / "armpose_ros" / "dashboard" / "static"
    for rel in ("index.html", "dashboard.js", "dashboard.css", "vendor/uplot/uPlot.iife.min.js",
                "vendor/uplot/uPlot.min.css", "vendor/uplot/LICENSE", "vendor/uplot/VERSION"):
        assert (static / rel).read_bytes() == (STATIC / rel).read_bytes(), rel
    env = dict(os.environ, **ros_env, PYTHONPATH=str(site), AMENT_PREFIX_PATH=str(prefix))
    env.pop("ARMPOSE_DASHBOARD_TOKEN", None)
    r = subprocess.run([str(exe), "--ros-args", "-p", "host:=0.0.0.0"], env=env, capture_output=True, text=True,
                       timeout=60)  # the installed executable runs (and refuses this address without a token)
    assert r.returncode == 2 and "refusing to serve the dashboard on 0.0.0.0" in r.stderr, r.stdout + r.stderr


def test_the_dashboard_docs_list_every_parameter_with_its_default():
    import json
    import re

    from armpose_ros.params import DASHBOARD_PARAMETERS

    text = (ROOT / "docs" / "dashboard.md").read_text()
    rows = dict(re.findall(r"^\| `(\w+)` \| `([^`]*)` \|", text, re.M))
    assert set(rows) == set(DASHBOARD_PARAMETERS)
    for name, p in DASHBOARD_PARAMETERS.items():
        d = p.default
        assert rows[name] == (d or '""') if isinstance(d, str) else json.loads(rows[name]) == d, name
        assert len(p.description) > 10, name


def test_every_check_the_monitor_publishes_is_shown_as_checked_or_not():
    """The page's two lists cover the monitor's ``check`` values exactly: a new one cannot show as OK unnoticed."""
    from armpose_ros.dashboard.state import CHECKED, NOT_CHECKED_TEXT
    from armpose_ros.monitor import Check

    assert set(CHECKED) | set(NOT_CHECKED_TEXT) == {c.value for c in Check}
    assert not set(CHECKED) & set(NOT_CHECKED_TEXT)
