"""Scoring a replay (offline.bags.score) against a scenario's ground truth, on a hand-made recording whose
answers are known: detections and delays, false alarms on healthy stretches, isolation, occlusions,
estimation error; the markdown / JSON / PNG report."""
import json
import math

import numpy as np
import pytest

from armpose_ros.replay import open_writer, typestore
from offline.bags.scenario import build_bag, load_scenario
from offline.bags.score import JOINTS, load_ground_truth, read_diagnostics, score, score_bag

T0 = 1767225600.0
OK, WARN, ERROR, STALE = 0, 1, 2, 3


@pytest.fixture(scope="module")
def scenario_bag(tmp_path_factory):
    out = tmp_path_factory.mktemp("score") / "bag"
    build_bag(load_scenario({
        "name": "scored", "duration": 30.0, "images": "blank", "rates": {"image": 5.0},
        "trajectory": {"kind": "sweep", "joints": [1, 2, 3]},
        "faults": [{"kind": "offset", "joint": 2, "start": 5.0, "end": 8.0, "size": 10},
                   {"kind": "offset", "joint": 4, "start": 12.0, "end": 14.0, "size": 12},  # missed below
                   {"kind": "dropout", "start": 17.0, "end": 19.0}],
        "occlusions": [{"start": 24.0, "end": 27.0}]}), out, progress=False)
    return out


def _timeline():
    """(t relative, per-joint levels, messages): what a node might have said."""
    rows = []
    for t in np.arange(0.0, 30.01, 0.25):
        lv = [OK] * 6
        msg = ["encoder agrees with the camera"] * 6
        if 5.6 <= t < 9.5:
            lv[1] = ERROR  # offset on a2 detected after 0.6 s (at 5.75, the first sample >= 5.6)
        if 6.0 <= t < 6.5:
            lv[0] = WARN  # an isolation error during the a2 fault
        if 18.0 <= t < 19.5:
            lv = [STALE] * 6
            msg = ["no encoder data (joint_states) for 1.0 s"] * 6
        if 10.0 <= t < 10.75:
            lv[5] = WARN  # a false alarm on a healthy stretch
        if 24.25 <= t < 27.0:
            msg[4] = msg[5] = "cannot be checked now (low confidence)"
        if 2.0 <= t < 3.0:
            msg[0] = "encoder agrees with the camera; ERROR threshold only (too vague for WARN)"
        if 5.0 <= t < 5.5:  # the a2 offset's first statuses: checked against ERROR only
            msg[1] = "encoder agrees with the camera; ERROR threshold only (too vague for WARN)"
        if 12.5 <= t < 13.5:
            msg[3] = "cannot be checked now (low confidence)"  # during the missed a4 offset
        if 5.6 <= t < 6.2:  # the a2 offset's first alarms: the encoder's jump alone, the camera confirms it at 6.25
            msg[1] = ("encoder jumped +10.0 deg between two samples (no arm moves like that; step check, WARN: "
                      "the camera does not confirm it yet)")
        rows.append((t, lv, msg, [_check(lv[j], msg[j]) for j in range(6)], [_raised(lv[j], msg[j]) for j in range(6)]))
    return rows


def _check(level, message) -> str:
    """The ``check`` key the node would have published with this status."""
    if level == STALE:
        return "stale"
    if "low confidence" in message:
        return "low_confidence"
    return "error_only" if "ERROR threshold only" in message else "warn_and_error"


def _raised(level, message) -> str:
    if level not in (WARN, ERROR):
        return "none"
    return "encoder_jump" if "does not confirm" in message else "camera"


def write_recording(out, scenario_bag, words=lambda m: m):
    """The timeline above as a recording of /diagnostics and the estimate; ``words`` rewords each message."""
    ts = typestore()
    T = ts.types
    Time, Header = T["builtin_interfaces/msg/Time"], T["std_msgs/msg/Header"]
    KV, DS, DA = T["diagnostic_msgs/msg/KeyValue"], T["diagnostic_msgs/msg/DiagnosticStatus"], \
        T["diagnostic_msgs/msg/DiagnosticArray"]
    JS = T["sensor_msgs/msg/JointState"]

    def stamp(t):
        ns = int(round((T0 + t) * 1e9))
        return Time(sec=ns // 10**9, nanosec=ns % 10**9)

    from offline.bags.score import read_joint_states
    tt, qt = read_joint_states(scenario_bag, "/ground_truth/joint_states")
    w = open_writer(out)
    with w:
        cd = w.add_connection("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray", typestore=ts)
        ce = w.add_connection("/armpose_estimator/joint_states", "sensor_msgs/msg/JointState", typestore=ts)
        warn, err = [3.0, 3.0, 4.0, 6.0, 6.0, 12.0], [6.0, 6.0, 8.0, 12.0, 12.0, 25.0]
        for t, lv, msg, check, raised in _timeline():
            st = []
            for j, name in enumerate(JOINTS):
                vals = [KV(key="warn threshold (deg)", value=f"{warn[j]:.3f}"),
                        KV(key="error threshold (deg)", value=f"{err[j]:.3f}"),
                        KV(key="confidence", value="0.200" if check[j] == "low_confidence" else "0.950"),
                        KV(key="check", value=check[j]), KV(key="raised by", value=raised[j]),
                        KV(key="image stamp (s)", value=f"{T0 + t - 0.05:.6f}")]
                st.append(DS(level=lv[j], name=f"armpose_estimator: {name}", message=words(msg[j]), hardware_id="hw",
                             values=vals))
            st.append(DS(level=OK, name="armpose_estimator: pipeline", message=words("running"), hardware_id="hw",
                         values=[KV(key="state", value="running")]))
            a = DA(header=Header(stamp=stamp(t), frame_id=""), status=st)
            w.write(cd, int(round((T0 + t) * 1e9)), ts.serialize_cdr(a, DA.__msgtype__))
        err_deg = np.array([1.0, -2.0, 0.5, 3.0, -4.0, 10.0])
        for t in np.arange(0.0, 30.0, 0.2):
            q = np.array([np.interp(T0 + t, tt, qt[:, j]) for j in range(6)]) + np.radians(err_deg)
            m = JS(header=Header(stamp=stamp(t), frame_id=""), name=list(JOINTS), position=q, velocity=np.zeros(0),
                   effort=np.zeros(0))
            w.write(ce, int(round((T0 + t + 0.05) * 1e9)), ts.serialize_cdr(m, JS.__msgtype__))
    (out / "session.json").write_text(json.dumps({"hardware_id": "hw", "estimator": "synthetic"}))
    return out


@pytest.fixture(scope="module")
def recording(scenario_bag, tmp_path_factory):
    return write_recording(tmp_path_factory.mktemp("rec") / "rec", scenario_bag)


def test_ground_truth_and_diagnostics_are_read(scenario_bag, recording):
    gt = load_ground_truth(scenario_bag)
    assert [f["kind"] for f in gt["faults"]] == ["offset", "offset", "dropout"]
    ds = read_diagnostics(recording, "hw")
    assert len(ds.t) == len(_timeline()) and ds.level.shape == (len(ds.t), 6)
    assert ds.warn_deg.tolist() == [3.0, 3.0, 4.0, 6.0, 6.0, 12.0]
    assert read_diagnostics(recording, "other").t.size == 0  # statuses of another node are not ours


def test_score_of_a_known_recording(scenario_bag, recording, tmp_path):
    sc = score_bag(scenario_bag, recording, out_dir=tmp_path, recovery_s=3.0, warmup_s=1.0, grace_s=1.0)
    off2, off4, drop = sc.faults
    assert off2["detected"] and off2["delay_s"] == pytest.approx(0.75) and off2["error_delay_s"] == pytest.approx(0.75)
    assert off2["image_stamp_delay_s"] == pytest.approx(0.70)
    assert off2["camera_delay_s"] == pytest.approx(1.25)  # the first alarm with the camera's evidence
    assert off2["max_encoder_error_deg"] == pytest.approx(10.0, abs=1e-6) and off2["exceeds_error_at"] == 0.0
    assert not off4["detected"] and off4["delay_s"] is None
    # statuses at 12.0, 12.25, ..., 15.0 (the fault + 1 s grace): 4 of the 13 could not check a4
    assert off4["warn_checked_fraction"] == off4["error_checked_fraction"] == pytest.approx(9 / 13, abs=1e-3)
    assert off2["warn_checked_fraction"] == pytest.approx(15 / 17, abs=1e-3) and off2["error_checked_fraction"] == 1.0
    assert "warn_checked_fraction" not in drop
    # coverage: 121 statuses, 6 of them STALE (18.0-19.25 s); a1 ERROR-only in 4, a2 in 2, a4 unchecked in 4,
    # a5-a6 in 11
    assert sc.coverage["statuses"] == [115] * 6
    assert sc.coverage["warn_checked"] == [111, 113, 115, 111, 104, 104]
    assert sc.coverage["error_checked"] == [115, 115, 115, 111, 104, 104]
    assert drop["detected"] and drop["delay_s"] == pytest.approx(1.0) and "no encoder data" in drop["message"]
    # healthy: [1, 5) + [11, 12) + [22, 30) minus nothing else = 4 + 1 + 8 s
    assert sc.healthy_s == pytest.approx(13.0)
    assert sc.false_alarms == []  # the a6 WARN at 10 s lies in the a2 fault's recovery (8 + 3 = 11): not healthy
    assert [(i["joint"], i["t"]) for i in sc.isolation] == [("joint_a1", 6.0)]
    assert sc.error_time_healthy_s == 0.0
    occ = sc.occlusions[0]
    assert occ["joints"] == ["joint_a5", "joint_a6"] and not occ["any_error"]
    assert occ["low_confidence_fraction"] == pytest.approx(11 / 12, abs=1e-3) and occ["first_low_confidence_s"] == 0.25
    e = sc.errors_deg
    np.testing.assert_allclose(np.median(e, axis=0), [1.0, 2.0, 0.5, 3.0, 4.0, 10.0], atol=1e-6)
    assert len(sc.plots) == 2 and all((tmp_path / p.split("/")[-1]).is_file() for p in sc.plots)


def test_false_alarm_on_a_healthy_stretch_and_the_report(scenario_bag, recording, tmp_path):
    s, md, js = score([(scenario_bag, recording)], tmp_path, name="fd", recovery_s=1.0, grace_s=1.0, title="known")
    # with a 1 s recovery the a6 WARN at 10 s lies on a healthy stretch: one false alarm
    fa = s["false_alarms"]
    assert fa["warn_or_error"] == 1 and fa["error"] == 0 and fa["list"][0]["joint"] == "joint_a6"
    assert fa["list"][0]["duration_s"] == pytest.approx(0.75)
    assert s["healthy_min"] == pytest.approx((4 + 3 + 2 + 10) / 60.0, abs=1e-3)  # [1,5) [9,12) [15,17) [20,30)
    assert s["faults_by_kind"]["offset"] == {"count": 2, "detected": 1, "detection_rate": 0.5, "delay_median_s": 0.75,
                                             "delay_max_s": 0.75, "error_detected": 1, "camera_detected": 1,
                                             "alarm_share_median": 0.375, "alarm_after_end_max_s": 1.5}
    c = s["criteria"]
    assert not c["offsets_detected_within_1s"]["pass"] and c["offsets_detected_within_1s"]["required"] == 2
    assert c["offsets_detected_within_1s"]["camera_confirmed_in_time"] == 0  # the a2 offset: by the camera at 1.25 s
    assert "joint_a4 +12 deg at 12.0 s (delay None; its statuses checked WARN in 69%, ERROR in 69%)" in \
        c["offsets_detected_within_1s"]["missed"][0]
    # the a2 ERROR lasts until 9.5 s, 0.5 s into the healthy stretch that starts 1 s after the fault: the fault's
    # alarm lingering (its alarm_after_end_s), not an ERROR raised on a healthy stretch
    assert c["no_error_on_healthy_stretches"]["pass"]
    assert c["no_error_on_healthy_stretches"]["error_time_s"] == 0.0
    assert s["faults_by_kind"]["offset"]["alarm_after_end_max_s"] == pytest.approx(1.5)
    assert c["at_most_1_false_warn_per_minute"]["false_warn_per_minute"] == pytest.approx(60 / 19, abs=1e-3)
    assert not s["pass"]
    assert math.isclose(s["estimation_error_deg"]["all"]["joint_a6"]["rmse"], 10.0, abs_tol=1e-3)
    assert json.loads(js.read_text())["criteria"] == json.loads(json.dumps(c))
    text = md.read_text()
    for part in ("# known", "| offsets detected within 1s | FAIL |", "| offset | 2 | 1 | 0.50 |", "## Occlusions",
                 "![scored_timeline](scored_timeline.png)", "| scored | dropout | all |",
                 "(not dropouts): detected 0.88, missed 0.69.", "## Coverage",
                 "| WARN threshold checked | 0.96 | 0.98 | 1.00 | 0.96 | 0.90 | 0.90 |"):
        assert part in text, part


def test_the_demo_prints_the_coverage(scenario_bag, recording, tmp_path, capsys):
    from offline.bags.demo import print_score

    s, _md, _js = score([(scenario_bag, recording)], tmp_path, name="fd", title="known")
    print_score(s, tmp_path / "fd.md")
    out = capsys.readouterr().out
    line = next(ln for ln in out.splitlines() if "checked against" in ln)
    # 111, 113, 115, 111, 104, 104 of 115 statuses at WARN; a4-a6 unchecked entirely in some (test above)
    assert line.strip() == ("checked against WARN / ERROR (% of the statuses): a1 96/100  a2 98/100  a3 100/100  "
                            "a4 96/96  a5 90/90  a6 90/90"), line


def _without_messages(x):
    """A score with the human-readable messages it quotes left out."""
    if isinstance(x, dict):
        return {k: _without_messages(v) for k, v in x.items() if k not in ("message", "plots")}
    if isinstance(x, list):
        return [_without_messages(v) for v in x]
    return x


def test_rewording_the_messages_changes_no_score(scenario_bag, recording, tmp_path):
    """The scorer reads what was checked and what raised an alarm from the statuses' keys, never their wording."""
    reworded = write_recording(tmp_path / "reworded", scenario_bag,
                               words=lambda m: f"reworded: {m[::-1].upper()} (not compared; cannot be checked now)")
    a, _, _ = score([(scenario_bag, recording)], tmp_path / "a", name="a", plots=False)
    b, _, _ = score([(scenario_bag, reworded)], tmp_path / "b", name="b", plots=False)
    assert _without_messages(a) == _without_messages(b)
    assert a["faults_by_kind"]["offset"]["camera_detected"] == 1  # a score that depends on the keys
    sa, sb = score_bag(scenario_bag, recording, plots=False), score_bag(scenario_bag, reworded, plots=False)
    assert sa.coverage == sb.coverage and sa.coverage["warn_checked"] == [111, 113, 115, 111, 104, 104]
    assert [f["camera_delay_s"] for f in sa.faults] == [f["camera_delay_s"] for f in sb.faults]


def test_a_recording_without_the_check_key_is_refused(scenario_bag, tmp_path):
    ts = typestore()
    T = ts.types
    KV, DS, DA = T["diagnostic_msgs/msg/KeyValue"], T["diagnostic_msgs/msg/DiagnosticStatus"], \
        T["diagnostic_msgs/msg/DiagnosticArray"]
    Header, Time = T["std_msgs/msg/Header"], T["builtin_interfaces/msg/Time"]
    out = tmp_path / "old"
    with open_writer(out) as w:
        cd = w.add_connection("/diagnostics", "diagnostic_msgs/msg/DiagnosticArray", typestore=ts)
        st = [DS(level=OK, name=f"armpose_estimator: {n}", message="ok", hardware_id="hw",
                 values=[KV(key="confidence", value="0.9")]) for n in JOINTS]
        a = DA(header=Header(stamp=Time(sec=int(T0), nanosec=0), frame_id=""), status=st)
        w.write(cd, int(T0 * 1e9), ts.serialize_cdr(a, DA.__msgtype__))
    with pytest.raises(ValueError, match="no 'check' key"):
        read_diagnostics(out, "hw")


def test_by_default_detection_is_during_the_fault_and_an_alarm_after_it_is_reported(scenario_bag, recording):
    """The defaults: an alarm counts as a detection only while the fault lasts; how long it lingers after the fault's
    end, and the share of the fault it covered, are reported; nothing after a fault is left out of the healthy
    time."""
    sc = score_bag(scenario_bag, recording, plots=False)
    off2, off4, drop = sc.faults
    assert off2["detected"] and off2["alarm_share"] == pytest.approx((8.0 - 5.75) / 3.0, abs=1e-3)
    assert off2["alarm_after_end_s"] == pytest.approx(1.5)  # ERROR until 9.5 s, the offset ended at 8 s
    assert off4["alarm_share"] == 0.0 and off4["alarm_after_end_s"] is None
    # healthy: [1, 30) less the faults [5, 8) [12, 14) [17, 19): 29 - 3 - 2 - 2 s
    assert sc.healthy_s == pytest.approx(29.0 - 7.0)
    # the a6 WARN raised at 10 s, after the a2 offset ended (8 s), is a false alarm now
    assert [(a["joint"], a["t"]) for a in sc.false_alarms] == [("joint_a6", 10.0)]
    assert sc.error_time_healthy_s == 0.0  # the a2 ERROR that lingers is the fault's (alarm_after_end_s)


def test_a_false_alarm_just_after_a_fault_on_its_joint_is_tied_to_that_fault():
    from offline.bags.score import AFTER_END_S, _after_fault_end

    faults = [{"bag": "b", "joint_name": "joint_a4", "kind": "drift", "start": 10.0, "end": 15.0, "size": 3.0},
              {"bag": "b", "joint_name": "all", "kind": "dropout", "start": 30.0, "end": 32.0, "size": None}]
    assert _after_fault_end({"bag": "b", "joint": "joint_a4", "t": 15.4}, faults) == "drift"
    assert _after_fault_end({"bag": "b", "joint": "joint_a5", "t": 15.4}, faults) is None  # another joint
    assert _after_fault_end({"bag": "b", "joint": "joint_a4", "t": 15.0 + AFTER_END_S + 0.1}, faults) is None
    assert _after_fault_end({"bag": "b", "joint": "joint_a2", "t": 32.5}, faults) == "dropout"
    assert _after_fault_end({"bag": "c", "joint": "joint_a4", "t": 15.4}, faults) is None
