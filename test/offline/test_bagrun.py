"""A replay or an estimate cache made with other model files (same path) or settings is known stale."""
import json

from offline.bags.bagrun import model_fingerprint, recorded_otherwise, replay_fingerprint, stale_recording


def fake_model(folder, onnx=b"graph", fovea=b"second stage"):
    folder.mkdir(parents=True, exist_ok=True)
    m = folder / "m.onnx"
    m.write_bytes(onnx)
    m.with_suffix(".json").write_text(json.dumps({"fovea": {"file": "m_fovea.onnx"}}))
    (folder / "m_fovea.onnx").write_bytes(fovea)
    return m


def test_model_fingerprint_follows_every_file_of_the_model(tmp_path):
    m = fake_model(tmp_path / "a")
    same = fake_model(tmp_path / "b")
    assert model_fingerprint(m) == model_fingerprint(same)  # the content, not the folder
    assert model_fingerprint(fake_model(tmp_path / "c", onnx=b"graph 2")) != model_fingerprint(m)
    assert model_fingerprint(fake_model(tmp_path / "d", fovea=b"fovea 2")) != model_fingerprint(m)
    meta = fake_model(tmp_path / "e")
    meta.with_suffix(".json").write_text(json.dumps({"fovea": {"file": "m_fovea.onnx"}, "x": 1}))
    assert model_fingerprint(meta) != model_fingerprint(m)


def write_session(rec, model, params, **extra):
    rec.mkdir(parents=True, exist_ok=True)
    d = {"estimator": "model", "model_path": str(model), "in_process": True, "params": params, **extra}
    d["fingerprint"] = replay_fingerprint("model", model, params)
    (rec / "session.json").write_text(json.dumps(d))
    return rec


def test_a_recording_goes_stale_when_the_model_at_its_path_changes(tmp_path):
    m = fake_model(tmp_path / "model")
    params = {"hardware_id": "hw_1", "diagnostics_period_s": 0.5, "onnx_threads": 2, "model_path": str(m)}
    rec = write_session(tmp_path / "rec", m, params)
    assert stale_recording(rec) is None
    # the per-session hardware id does not count; a parameter does
    assert replay_fingerprint("model", m, {**params, "hardware_id": "hw_2"}) == replay_fingerprint("model", m, params)
    assert replay_fingerprint("model", m, {**params, "persistence_s": 0.1}) != replay_fingerprint("model", m, params)
    m.write_bytes(b"a new model shipped at the same path")
    assert "another model" in stale_recording(rec)
    old = json.loads((rec / "session.json").read_text())
    del old["fingerprint"]
    (rec / "session.json").write_text(json.dumps(old))
    assert "before recordings carried a fingerprint" in stale_recording(rec)
    assert stale_recording(tmp_path / "nothing") == "no session.json"


def test_a_recording_made_otherwise_is_not_kept(tmp_path):
    m = fake_model(tmp_path / "model")
    rec = write_session(tmp_path / "rec", m, {"diagnostics_period_s": 0.5, "onnx_threads": 2})
    assert recorded_otherwise(rec, "model", m, {"diagnostics_period_s": 0.5, "onnx_threads": 2}, True) is None
    assert "onnx_threads" in recorded_otherwise(rec, "model", m, {"diagnostics_period_s": 0.5, "onnx_threads": 1}, True)
    # a candidate threshold set then, the defaults now (or the other way round): made otherwise
    cand = write_session(tmp_path / "cand", m, {"diagnostics_period_s": 0.5, "warn_threshold_deg": [5.0] * 6})
    assert "warn_threshold_deg" in recorded_otherwise(cand, "model", m, {"diagnostics_period_s": 0.5}, True)
    assert "persistence_s" in recorded_otherwise(rec, "model", m, {"diagnostics_period_s": 0.5, "onnx_threads": 2,
                                                                   "persistence_s": 0.2}, True)
    assert "not oracle" in recorded_otherwise(rec, "oracle", None, {}, True)
    assert "not " in recorded_otherwise(rec, "model", tmp_path / "other.onnx", {}, True)
    assert "in-process" in recorded_otherwise(rec, "model", m, {"diagnostics_period_s": 0.5, "onnx_threads": 2}, False)


def load_fault_benchmark():
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[2] / "benchmarks" / "fault_detection.py"
    spec = importlib.util.spec_from_file_location("fault_detection_benchmark", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_fault_benchmark_takes_a_candidate_parameters_file_and_refuses_a_wrong_one(tmp_path):
    import pytest

    fd = load_fault_benchmark()
    quiet = tmp_path / "quiet.yaml"
    quiet.write_text("armpose_estimator:\n  ros__parameters:\n    warn_threshold_deg: [9, 9, 9, 9, 9, 9]\n"
                     "    error_threshold_deg: [12, 12, 12, 12, 12, 12]\n")
    p = fd.params_file_overrides(quiet)
    assert set(p) == {"warn_threshold_deg", "error_threshold_deg"} and len(p["warn_threshold_deg"]) == 6
    typo = tmp_path / "typo.yaml"
    typo.write_text("armpose_estimator:\n  ros__parameters:\n    warn_treshold_deg: [1, 2, 3, 4, 5, 6]\n")
    with pytest.raises(SystemExit, match="no parameter.*warn_treshold_deg"):
        fd.params_file_overrides(typo)
    other = tmp_path / "other.yaml"
    other.write_text("some_other_node:\n  ros__parameters:\n    x: 1\n")
    with pytest.raises(SystemExit, match="not a parameters file for armpose_estimator"):
        fd.params_file_overrides(other)
    with pytest.raises(SystemExit, match="needs --out"):
        fd.main(["--params-file", str(quiet), "--estimator", "model"])


def test_the_monitor_rerun_offline_on_recorded_inputs_scores_as_the_node_did(tmp_path):
    """--remonitor: the quick bag replayed once through the node (oracle estimator), then today's monitor on the
    inputs the replay recorded: the same faults found, at about the same times, and the same false alarms; a
    candidate threshold set changes what it finds."""
    import numpy as np

    fd = load_fault_benchmark()
    work, node_out, offline_out = tmp_path / "work", tmp_path / "node", tmp_path / "offline"
    common = ["--quick", "--estimator", "oracle", "--work", str(work)]
    fd.main([*common, "--out", str(node_out)])
    rec = np.load(work / "recordings" / "fd_quick" / "monitor_inputs.npz")
    n = len(rec["stamp"])
    assert n > 100 and rec["seeded"].shape == rec["seeded_sigma"].shape == (n, 6)
    assert rec["costs"].shape == (n, 2) and rec["twin_costs"].shape == (n, 3)  # NaN here: the oracle fits nothing
    fd.main([*common, "--remonitor", "--out", str(offline_out)])
    node = json.loads((node_out / "fault_detection.json").read_text())
    offline = json.loads((offline_out / "fault_detection.json").read_text())
    assert offline["run"]["remonitor"] is True
    assert [f["detected"] for f in offline["faults"]] == [f["detected"] for f in node["faults"]]
    assert any(f["detected"] for f in node["faults"])
    for a, b in zip(node["faults"], offline["faults"], strict=True):
        if a["detected"]:
            assert abs(a["delay_s"] - b["delay_s"]) < 0.6, (a, b)  # per frame, against the node's publishing
    assert offline["false_alarms"]["error"] == node["false_alarms"]["error"]
    deaf = tmp_path / "deaf.yaml"  # thresholds nothing exceeds, the step and evidence checks off
    deaf.write_text("armpose_estimator:\n  ros__parameters:\n    warn_threshold_deg: [170, 170, 170, 170, 170, 170]\n"
                    "    error_threshold_deg: [175, 175, 175, 175, 175, 175]\n"
                    "    step_warn_threshold_deg: [180, 180, 180, 180, 180, 180]\n"
                    "    step_error_threshold_deg: [180, 180, 180, 180, 180, 180]\n"
                    "    step_jump_warn: false\n"
                    "    evidence_short_warn_deg: [180, 180, 180, 180, 180, 180]\n"
                    "    evidence_long_warn_deg: [180, 180, 180, 180, 180, 180]\n")
    fd.main([*common, "--remonitor", "--params-file", str(deaf), "--out", str(tmp_path / "deaf")])
    quiet = json.loads((tmp_path / "deaf" / "fault_detection.json").read_text())
    found = [f["detected"] for f in quiet["faults"] if f["kind"] != "dropout"]
    assert not any(found) and np.isfinite(quiet["total_duration_min"])
