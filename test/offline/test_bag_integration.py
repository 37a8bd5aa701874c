"""Acceptance: short rendered scenario bags replayed through the running estimator node with the shipped model.

Each scenario (config/scenarios/test_*.yaml, 640x480 at 30 Hz, 3-4 s) is rendered once and cached
under data/bags/test/; offline.bags.bagrun replays it at its recorded rate (raw CDR) into an in-process
EstimatorNode and records /diagnostics and the estimates; the assertions read the recording.

The estimator is the shipped model (models/kr6r900sixx.onnx); the tests skip when it is missing.
ARMPOSE_BAG_TEST_ESTIMATOR=oracle runs the same tests with the ground-truth test double
(offline.bags.bagrun.OracleEstimator) instead: it checks the harness, not the model.
"""
import os
import re
from pathlib import Path

import numpy as np
import pytest

from armpose_ros.monitor import LOW_CONFIDENCE
from offline.bags.score import read_diagnostics

ROOT = Path(__file__).resolve().parents[2]
CACHE = ROOT / "data" / "bags" / "test"
ESTIMATOR = os.environ.get("ARMPOSE_BAG_TEST_ESTIMATOR", "model")
OK, WARN, ERROR, STALE = 0, 1, 2, 3
PARAMS = {"diagnostics_period_s": 0.25, "onnx_threads": 2}


def scenario_bag(name: str) -> Path:
    from offline.bags.scenario import cached_bag

    return cached_bag(name, CACHE)


@pytest.fixture(scope="module")
def estimator():
    if ESTIMATOR == "model":
        from offline.bags.bagrun import shipped_model
        if not shipped_model().is_file():
            pytest.skip(f"the shipped model {shipped_model()} is missing (or set ARMPOSE_BAG_TEST_ESTIMATOR=oracle)")
    elif ESTIMATOR != "oracle":
        pytest.fail(f"ARMPOSE_BAG_TEST_ESTIMATOR must be model or oracle, got {ESTIMATOR!r}")
    return ESTIMATOR


def replay(name, tmp_path, estimator):
    """Replay the scenario through the node; (diagnostics on the scenario time axis, the ground truth)."""
    from offline.bags.bagrun import run_session
    from offline.bags.score import load_ground_truth

    bag = scenario_bag(name)
    res = run_session(bag, tmp_path / "rec", estimator=estimator, params=PARAMS, settle_s=0.6)
    gt = load_ground_truth(bag)
    ds = read_diagnostics(tmp_path / "rec", res.hardware_id)
    ds.t = ds.t - gt["start_time"]
    assert len(ds.t) > 5, "no diagnostics recorded"
    assert res.node_counts.get("processed", 0) > 0.5 * res.published["/camera/image_raw"], res.node_counts
    return ds, gt


def first(ds, pred):
    return next((float(t) for k, t in enumerate(ds.t) if pred(k)), None)


def test_healthy_motion_gives_no_error(ros_env, tmp_path, estimator):
    ds, _gt = replay("test_healthy", tmp_path, estimator)
    errors = [(float(ds.t[k]), j + 1, ds.message[k][j]) for k in range(len(ds.t)) for j in range(6)
              if ds.level[k, j] == ERROR]
    assert not errors, errors
    assert not (ds.pipeline_level == ERROR).any(), ds.pipeline_message


def test_offset_on_joint_2_gives_error_on_joint_2_alone_within_1s(ros_env, tmp_path, estimator):
    ds, gt = replay("test_offset_j2", tmp_path, estimator)
    f = gt["faults"][0]
    assert (f["kind"], f["joint"], f["size"]) == ("offset", 2, 10.0)
    t_err = first(ds, lambda k: ds.level[k, 1] == ERROR)
    assert t_err is not None, "no ERROR on joint_a2"
    assert f["start"] <= t_err <= f["start"] + 1.0, f"ERROR on joint_a2 {t_err - f['start']:.2f} s after the offset"
    others = [(float(ds.t[k]), j + 1) for k in range(len(ds.t)) for j in (0, 2, 3, 4, 5) if ds.level[k, j] == ERROR]
    assert not others, f"ERROR on other joints: {others}"
    k = next(k for k in range(len(ds.t)) if ds.level[k, 1] == ERROR)
    msg = ds.message[k][1]
    assert "possible encoder fault" in msg
    jumped = re.search(r"encoder jumped ([-+]\d+\.\d) deg", msg)  # the step check: the encoder's own jump
    assert ds.discrepancy[k, 1] >= ds.error_deg[1] or (jumped and 8.0 <= float(jumped.group(1)) <= 12.0), msg


def test_an_offset_alarm_lasts_as_long_as_the_offset_and_the_encoders_return_raises_nothing(ros_env, tmp_path,
                                                                                          estimator):
    ds, gt = replay("test_offset_return_j2", tmp_path, estimator)
    f = gt["faults"][0]
    t_err = first(ds, lambda k: ds.level[k, 1] == ERROR)
    assert t_err is not None and f["start"] <= t_err <= f["start"] + 1.0, t_err
    during = (ds.t >= t_err) & (ds.t < f["end"])
    assert (ds.level[during, 1] >= WARN).all(), "the alarm dropped while the offset lasted"
    after = ds.t >= f["end"] + 1.5
    assert after.any() and (ds.level[after, 1] == OK).all(), "an alarm after the encoder came back to the truth"
    onsets = [float(ds.t[k]) for k in range(1, len(ds.t)) if ds.t[k] > f["end"]
              and ds.level[k, 1] >= WARN and ds.level[k - 1, 1] < WARN]
    assert not onsets, f"alarms raised after the offset ended: {onsets}"


def test_stuck_joint_1_encoder_while_moving_gives_error(ros_env, tmp_path, estimator):
    ds, gt = replay("test_stuck_j1", tmp_path, estimator)
    f = gt["faults"][0]
    assert (f["kind"], f["joint"]) == ("stuck", 1)
    t_err = first(ds, lambda k: ds.level[k, 0] == ERROR)
    assert t_err is not None and f["start"] < t_err <= f["end"] + 0.5, t_err
    assert first(ds, lambda k: ds.level[k, 0] == ERROR and ds.t[k] < f["start"]) is None


def test_encoder_dropout_gives_stale_with_a_clear_message(ros_env, tmp_path, estimator):
    ds, gt = replay("test_dropout", tmp_path, estimator)
    f = gt["faults"][0]
    assert (f["kind"], f["joint"]) == ("dropout", "all")
    assert first(ds, lambda k: ds.t[k] < f["start"] and ds.level[k, 0] == OK and ds.t[k] > 0.3) is not None
    t_stale = first(ds, lambda k: f["start"] < ds.t[k] and all(ds.level[k, j] == STALE for j in range(6)))
    assert t_stale is not None and t_stale <= f["start"] + 1.6, t_stale
    k = next(k for k in range(len(ds.t)) if ds.t[k] == t_stale)
    assert all(ds.message[k][j].startswith("no encoder data (joint_states) for") for j in range(6)), ds.message[k]
    assert ds.pipeline_level[k] == WARN and "no encoder data on /joint_states" in ds.pipeline_message[k]


def test_occluded_wrist_gives_low_confidence_on_joints_5_and_6_and_no_error(ros_env, tmp_path, estimator):
    ds, gt = replay("test_occlusion", tmp_path, estimator)
    o = gt["occlusions"][0]
    assert o["joints"] == [5, 6]
    assert max(o["visibility"]["during"]) < 0.2, o["visibility"]  # the occluder really hides the wrist
    during = [k for k in range(len(ds.t)) if o["start"] <= ds.t[k] < o["end"]]
    assert during
    for j in (4, 5):  # the reported confidence of joints 5 and 6 is low while the wrist is hidden
        conf = ds.confidence[during, j]
        assert np.median(conf) < 0.1, (j + 1, np.round(conf, 3))
    low = [k for k in during if any(ds.check[k, j] == "low_confidence" for j in (4, 5))]
    assert all(LOW_CONFIDENCE in ds.message[k][j] for k in low for j in (4, 5) if ds.check[k, j] == "low_confidence")
    assert len(low) >= 0.5 * len(during), f"low confidence said in {len(low)} of {len(during)} statuses"
    errors = [(float(ds.t[k]), j + 1) for k in range(len(ds.t)) for j in range(6) if ds.level[k, j] == ERROR]
    assert not errors, errors
