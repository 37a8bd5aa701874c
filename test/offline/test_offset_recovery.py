"""benchmarks/offset_recovery.py's analysis on synthetic trajectories whose answers are known (no rendering)."""
import importlib.util
import math
from pathlib import Path

import numpy as np
import pytest

from armpose_ros.params import defaults

ROOT = Path(__file__).resolve().parents[2]


@pytest.fixture(scope="module")
def orc():
    spec = importlib.util.spec_from_file_location("offset_recovery", ROOT / "benchmarks" / "offset_recovery.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def trajectory(orc, seed: int, noise_deg: float = 1.0, bias_deg=(0.0,) * 6, duration: float = 95.0,
               rate: float = 10.0) -> dict:
    """A trajectory as render_trajectory caches it: the seeded discrepancy is the network's error (bias + noise), and
    with an offset o on joint j that error minus o on joint j."""
    rng = np.random.default_rng(seed)
    t = np.arange(0.0, duration, 1.0 / rate)
    n, no = len(t), len(orc.OFFSETS_DEG)
    err = np.radians(np.asarray(bias_deg) + rng.normal(0, noise_deg, (n, 6)))
    d = np.repeat(np.repeat(err[:, None, None, :], no, 1), 6, 2).astype(np.float32)
    for a, o in enumerate(orc.OFFSETS_DEG):
        for j in range(6):
            d[:, a, j, j] -= math.radians(o)
    return {"t": t, "q": np.zeros((n, 6)), "q_blind": np.zeros((n, 6)), "conf": np.ones((n, 6)), "d0": err,
            "d": d, "signs": np.ones((n, no, 6))}


def test_window_medians_wait_for_the_window_and_follow_it(orc):
    t = np.arange(0.0, 30.0, 0.1)
    d = np.where(t < 15.0, 1.0, 5.0)
    m = orc.window_medians(t, d, 10.0, 0.8)
    assert np.isnan(m[t < 7.95]).all() and m[np.searchsorted(t, 8.0)] == 1.0
    assert m[-1] == 5.0 and m[np.searchsorted(t, 19.0)] == 1.0  # 4 s of 10 in the new value: the median holds


def test_thresholds_scale_the_healthy_maxima_and_the_margin_silences_the_validation_set(orc):
    cfg = defaults()
    tune = [trajectory(orc, s, duration=70.0) for s in range(3)]
    val = [trajectory(orc, 10 + s, bias_deg=(0, 0, 0, 0, 0, 3.0 * (s == 0)), duration=70.0) for s in range(2)]
    short, long, tu = orc.validate_margins(tune, val, cfg)
    worst = np.asarray(tu["healthy_max_deg"])
    assert (worst[1] < worst[0]).all()  # a longer window's median varies less
    assert tu["margins"]["short"][:5] == [orc.MARGINS[0]] * 5  # the validation set is as quiet as the tuning set
    assert tu["margins"]["short"][5] is None or tu["margins"]["short"][5] > orc.MARGINS[0]  # a biased scene
    assert all(s >= w for s, w in zip(short[:5], worst[0][:5], strict=True))


def test_a_lasting_offset_is_found_and_the_healthy_replay_is_quiet(orc):
    cfg = defaults()
    trajs = [trajectory(orc, 20, duration=60.1)]
    mon = orc.monitor_config([4.0] * 6, [3.0] * 6, cfg)
    ev = orc.evaluate(trajs, mon, 60.0)
    assert ev["false_warn"] == [0] * 6 and ev["false_error"] == [0] * 6
    det = ev["detection"]
    assert det["10"]["p_warn_within"]["10"] == [1.0] * 6  # 10 deg: the short window, once 8 s of it have passed
    assert det["1"]["p_warn_within"]["60"] == [0.0] * 6  # 1 deg stays below the thresholds
    assert det["5"]["p_warn_within"]["1"] == [0.0] * 6  # no verdict from one second
    assert det["10"]["median_discrepancy_fraction"] == pytest.approx([1.0] * 6, abs=0.05)
    assert det["10"]["other_joints_warned"] == [0] * 6
    assert orc.smallest(det, "60") == [5.0] * 6


def test_the_nodes_evidence_thresholds_are_the_benchmarks():
    """The node's defaults are the thresholds the committed benchmark chose and scored."""
    import json

    r = json.loads((ROOT / "benchmarks" / "results" / "offset_recovery.json").read_text())
    d = defaults()
    assert d["evidence_short_warn_deg"] == r["short_warn_deg"] and d["evidence_long_warn_deg"] == r["long_warn_deg"]
    assert all(d[k] == v for k, v in r["config"].items())  # the windows it was scored with


def test_a_parameter_the_node_does_not_have_is_refused_before_any_rendering(orc):
    with pytest.raises(SystemExit, match="no parameter 'evidence_long_warn'"):
        orc.main(["--set", "evidence_long_warn=3", "--out", "/nonexistent"])
