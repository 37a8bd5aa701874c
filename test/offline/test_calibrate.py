"""offline.evaluation.calibrate: the fit's sigma_q scaled to the model's own errors on fresh renders, into the
metadata."""
import shutil

import numpy as np
import pytest

from armpose_ros.estimator import Estimator
from armpose_ros.metadata import ModelMetadata


def test_sigma_scale_recovers_a_known_miscalibration():
    from offline.evaluation.calibrate import sigma_scale

    rng = np.random.default_rng(0)
    sigma = np.radians(rng.uniform(0.1, 1.0, size=(4000, 3)))
    k = np.array([1.0, 8.0, 3.0])
    err = np.degrees(sigma) * k * rng.normal(size=sigma.shape)
    np.testing.assert_allclose(sigma_scale(err, sigma), k, rtol=0.06)
    observed = np.ones_like(err, dtype=bool)
    observed[:, 2] = False  # never seen: no evidence, no correction
    assert sigma_scale(err, sigma, observed)[2] == 1.0


@pytest.mark.parametrize("n", [5])
def test_calibrate_writes_the_metadata_and_holds_on_its_own_images(tiny_model, tmp_path, n):
    """Re-run on the calibration's own renders, the calibrated fit gives median |error| / sigma_q = 0.6745."""
    from offline.evaluation.calibrate import GAUSS_MEDIAN_ABS, calibrate
    from offline.evaluation.evaluate import TestRenderer, make_fitters, run_set, twin_resolved_errors

    onnx = tmp_path / "m.onnx"
    shutil.copy(tiny_model, onnx)
    shutil.copy(tiny_model.with_suffix(".json"), onnx.with_suffix(".json"))
    cal = calibrate(onnx, n_images=n, seed=11, progress=False)
    md = ModelMetadata.load(onnx.with_suffix(".json"))
    assert md.calibration == cal and (cal.images, cal.seed) == (n, 11)
    assert set(cal.sigma_scale) == {"paper", "refine", "refine_depth"}
    assert Estimator.load(onnx).fitter.sigma_scale.tolist() == list(cal.sigma_scale["refine"])

    from armpose_ros.inference import PerspectiveGeneratorRuntime

    rt = PerspectiveGeneratorRuntime(onnx, threads=1)
    fitters = make_fitters(rt.metadata)
    r = TestRenderer("gripper", 11)
    try:
        out = run_set(rt, fitters, r, np.arange(n), progress=False)
    finally:
        r.close()
    for m, f in fitters.items():
        np.testing.assert_allclose(f.sigma_scale, cal.sigma_scale[m], rtol=1e-3)
        e = twin_resolved_errors(md.robot, out["q"][m], out["q_true"])
        ratio = np.median(e / np.degrees(out["sigma_q"][m]), axis=0)
        np.testing.assert_allclose(ratio, GAUSS_MEDIAN_ABS, rtol=2e-3)
