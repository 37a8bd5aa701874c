"""The encoder-seeded fit on true images (shipped model): it leaves a wrong encoder behind instead of echoing it,
and the wrist search of the blind fit finds the wrist's basin."""
import numpy as np
import pytest

from armpose_ros.estimator import Estimator
from armpose_ros.paths import data_file

# (scene index, pose): link 1 well in view, scenes in which the network reads joint 1 within 1 deg
# (in other scenes of the same pose it errs 1-4 deg, at other poses up to 7: one frame cannot judge a few degrees)
POSES_DEG = [(i, (60, -45, 95, 30, -50, -60)) for i in (2, 4, 5)]


@pytest.fixture(scope="module")
def frames():
    from offline.evaluation.evaluate import TestRenderer

    est = Estimator.load(data_file("models", "kr6r900sixx.onnx"), threads=2)
    ren = TestRenderer("gripper", 4_400_001)
    try:
        out = []
        for i, q in POSES_DEG:
            s = ren.make(i, q=np.radians(q))
            est.reset()
            out.append((s["q"], est.estimate(s["image"])))
    finally:
        ren.close()
    return est, out


@pytest.mark.parametrize("k", range(len(POSES_DEG)))
def test_an_encoder_10_deg_off_on_joint_1_shows_a_discrepancy_of_at_least_8_deg(frames, k):
    est, out = frames
    q_true, e = out[k]
    healthy = est.seeded(e, q_true)
    assert abs(np.degrees(healthy.discrepancy[0])) < 1.0  # the scene reads joint 1 well (the network's own error)
    for off in (10.0, -10.0):
        enc = q_true.copy()
        enc[0] += np.radians(off)
        s = est.seeded(e, enc)
        d = np.degrees(s.discrepancy)
        assert abs(d[0]) >= 8.0 and np.sign(d[0]) == -np.sign(off), d  # the camera sees the arm where it is
        # it moved back by the offset: not an echo of the encoder, and the other joints are untouched
        assert np.degrees(healthy.discrepancy[0]) - d[0] == pytest.approx(off, abs=1.0)
        np.testing.assert_allclose(d[1:3], np.degrees(healthy.discrepancy[1:3]), atol=1.0)


def test_a_missing_encoder_value_is_not_compared(frames):
    est, out = frames
    q_true, e = out[0]
    enc = q_true.copy()
    enc[4] = np.nan
    s = est.seeded(e, enc)
    assert np.isnan(s.discrepancy[4]) and np.isfinite(np.delete(s.discrepancy, 4)).all()
    assert est.seeded(e, np.full(6, np.nan)) is None


def test_the_fits_costs_say_which_hypothesis_explains_the_image(frames):
    """The encoder's basin at the true pose explains the image about as well as the blind reading, a seeded fit
    stuck far from the image explains it worse, and the blind estimate's image twins are costed on its cloud."""
    est, out = frames
    for q_true, e in out:
        healthy = est.seeded(e, q_true)
        assert np.isfinite(e.cost) and healthy.cost <= 1.2 * e.cost
        wrong = q_true.copy()
        wrong[1:3] += np.radians([40.0, -60.0])  # the shoulder and elbow far off: a basin the cloud does not hold
        P = np.asarray(e.points)
        ok = np.isfinite(P).all(axis=1)
        assert est.fitter.costs(wrong, np.where(ok[:, None], P, 0.0), ok)[0] > 2.0 * e.cost
        tc = est.twin_costs(e)
        assert tc.shape == (3,) and np.isfinite(tc[0])  # the wrist flip is always within the limits here
        assert tc[0] <= 1.5 * e.cost  # the flip moves links 4-5 by millimetres: nearly the same cost
