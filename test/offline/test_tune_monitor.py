"""offline.bags.tune_monitor: its joint-by-joint replay is the FaultMonitor's, and the threshold choice."""
import numpy as np
import pytest

from armpose_ros.monitor import Level, MonitorConfig
from armpose_ros.sync import encoder_jumps
from offline.bags.tune_monitor import Recording, check_against_monitor, choose

J = tuple(f"joint_a{i}" for i in range(1, 7))


def synthetic(seed=0, n=900):
    """30 Hz frames: noisy estimates, confidence that comes and goes, an offset on a2, an encoder gap on a4."""
    rng = np.random.default_rng(seed)
    t = np.arange(n) / 30.0
    q_true = np.radians(np.stack([30 * np.sin(0.5 * t + k) for k in range(6)], 1))
    enc = q_true.copy()
    enc[(t > 10) & (t < 14), 1] += np.radians(12.0)
    enc[(t > 20) & (t < 24), 3] = np.nan
    q = q_true + np.radians(rng.normal(0, 2.0, q_true.shape))
    q[(t > 5) & (t < 6.5), 0] += np.radians(40.0)  # a gross estimation error for 1.5 s
    conf = np.clip(rng.uniform(0.2, 1.0, q.shape), 0, 1)
    r = object.__new__(Recording)
    r.name, r.stamp, r.q, r.conf, r.encoder = "synthetic", t, q, conf, enc
    r.stale = np.zeros(n, bool)
    r.stale[(t > 27) & (t < 28)] = True
    r.est = q
    r.signed = (q - enc + np.pi) % (2 * np.pi) - np.pi
    r.disc = np.abs(r.signed)
    # the encoder's jumps between frames, here on its 30 Hz stream itself
    r.jump = np.array([encoder_jumps(t, enc, t[k - 1] if k else -1.0, t[k]) for k in range(n)])
    return r


@pytest.mark.parametrize("seed,step", [(0, False), (1, False), (0, True)])
def test_the_joint_by_joint_replay_gives_the_monitors_levels(seed, step):
    r = synthetic(seed)
    kw = dict(step_warn_deg=(3.0,) * 6, step_error_deg=(8.0,) * 6, step_min_confidence=0.3) if step else {}
    warn = (40.0, 40.0, 40.0, 40.0, 40.0, 40.0) if step else (4.0, 4.0, 5.0, 8.0, 8.0, 12.0)
    error = (50.0,) * 6 if step else (10.0, 8.0, 12.0, 20.0, 20.0, 30.0)
    cfg = MonitorConfig(J, warn, error, min_confidence=0.9, **kw)
    check_against_monitor(r, cfg, None)  # raises on any difference
    lv = r.levels(cfg)
    assert (lv == Level.ERROR).any() and (lv == Level.STALE).any()  # the comparison covered alarms and staleness
    if step:  # the a2 offset (a 12 deg encoder jump) is the step check's: the absolute thresholds are far above it
        assert (lv[:, 1] == Level.ERROR).any()
        r.signed[:, 1] = 0.0  # a replay that lost the a2 offset would be caught
    r.disc[:, 1] = 0.0
    with pytest.raises(AssertionError, match="differs from the FaultMonitor"):
        check_against_monitor(r, cfg, None)


def test_thresholds_are_the_smallest_within_the_budget_for_every_larger_one():
    grid = [1.0, 2.0, 3.0, 4.0, 5.0, 10.0, 20.0]
    # joint 0: alarms fall with the threshold, but 5 deg has a bump above the budget
    fw = np.zeros((7, 6))
    fw[:, 0] = [50, 20, 1, 0, 3, 0, 0]
    fe = np.zeros((7, 6))
    fe[:, 0] = [50, 20, 5, 2, 1, 0, 0]
    fw[:, 1] = 100  # joint 1 never within budget
    fe[:, 1] = 1
    curves = {"grid_deg": grid, "false_warn": fw.tolist(), "false_error": fe.tolist(), "healthy_min": 10.0}
    warn, error = choose(curves, (2.0,) * 6, warn_budget=0.1, error_margin=1.0)
    assert warn[0] == 10.0  # 3 and 4 are within budget but 5 is not
    assert error[0] == 20.0  # above WARN and no false ERROR from there on
    assert warn[1] == 90.0 and error[1] == 180.0  # no usable check
    assert warn[2] == 2.0 and error[2] == 3.0  # no alarms at all: the floor, and the next step


def test_the_node_defaults_are_the_tuning_reports_set_and_a_valid_monitor_config():
    import json
    from pathlib import Path

    import yaml

    root = Path(__file__).resolve().parents[2]
    p = yaml.safe_load((root / "config" / "estimator.yaml").read_text())["armpose_estimator"]["ros__parameters"]
    r = json.loads((root / "reports" / "monitor_tuning.json").read_text())
    assert p["warn_threshold_deg"] == r["warn_threshold_deg"] and p["error_threshold_deg"] == r["error_threshold_deg"]
    MonitorConfig.from_params(p)  # raises when invalid
