"""Calibrate the fit's uncertainty on the model's own errors, and write it into the model metadata.

The fitter's ``sigma_q`` is a Gauss-Newton covariance that assumes independent point errors.
A network's errors are correlated within an image (it misplaces a whole link, not single
points), so that ``sigma_q`` comes out several times too small and the confidence the node
publishes (``P(|error| < 2 deg)``) claims a precision the model does not have.  This renders
fresh images (seeds disjoint from training and from the evaluation), runs them through the
runtime path, and sets per fit mode and joint

    sigma_scale = median(|error| / sigma_q) / 0.6745

(the ratio for a Gaussian), with the wrist twin resolved as the monitor compares it.  The median
keeps the scale to the typical image; the evaluation then checks the calibration on its own
images (``error_over_sigma_median``, ``within_tolerance_fraction`` against ``confidence_mean``).

    python -m offline.evaluation.calibrate --model models/kr6r900sixx.onnx          # 500 images, about 1 min
"""
from __future__ import annotations

import argparse
import os
import time
from dataclasses import replace
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from armpose_ros.inference import ModelFiles, PerspectiveGeneratorRuntime  # noqa: E402
from armpose_ros.metadata import FitCalibration, ModelMetadata  # noqa: E402
from offline.evaluation.evaluate import (  # noqa: E402
    TestRenderer,
    error_over_sigma,
    make_fitters,
    run_set,
    twin_resolved_errors,
)

CALIB_SEED_BASE = 3_000_017  # disjoint from training (small seeds) and the evaluation (1_000_003)
GAUSS_MEDIAN_ABS = 0.6745  # median |x| / sigma of a normal variable


def sigma_scale(errors_deg: np.ndarray, sigma_q_rad: np.ndarray, observed: np.ndarray | None = None) -> np.ndarray:
    """Per joint, median(|error| / sigma_q) / 0.6745 over the images where the joint was observed."""
    r = error_over_sigma(errors_deg, sigma_q_rad)
    ok = np.ones_like(r, dtype=bool) if observed is None else np.asarray(observed, dtype=bool)
    out = np.ones(r.shape[1])
    for j in range(r.shape[1]):
        if ok[:, j].any():
            out[j] = float(np.median(r[ok[:, j], j])) / GAUSS_MEDIAN_ABS
    return np.maximum(out, 1e-3)


def calibrate(model_path, n_images: int = 500, seed: int = CALIB_SEED_BASE, progress: bool = True,
              write: bool = True) -> FitCalibration:
    """Measure the calibration of ``model_path`` on ``n_images`` fresh renders; write it into its metadata."""
    runtime = PerspectiveGeneratorRuntime(model_path, threads=2)
    md = runtime.metadata
    fitters = make_fitters(md, calibrated=False)
    renderer = TestRenderer(md.tool.name, seed)
    try:
        out = run_set(runtime, fitters, renderer, np.arange(n_images), progress=progress)
    finally:
        renderer.close()
    scales = {}
    for m in fitters:
        e = twin_resolved_errors(md.robot, out["q"][m], out["q_true"])
        scales[m] = tuple(float(v) for v in sigma_scale(e, out["sigma_q"][m], out["confidence"][m] > 0))
    cal = FitCalibration(scales, images=int(n_images), seed=int(seed))
    if write:
        meta = ModelFiles.beside(Path(model_path)).metadata
        replace(ModelMetadata.load(meta), calibration=cal).save(meta)
    return cal


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", type=Path, required=True, help="ONNX model (its .json beside it gets the calibration)")
    p.add_argument("--images", type=int, default=500)
    p.add_argument("--seed", type=int, default=CALIB_SEED_BASE)
    a = p.parse_args(argv)
    t = time.time()
    cal = calibrate(a.model, a.images, a.seed)
    print(f"calibrated {a.model} on {a.images} fresh images in {time.time() - t:.0f} s; sigma_q scale per joint:")
    for m, v in cal.sigma_scale.items():
        print(f"  {m:13s} " + " ".join(f"{x:6.2f}" for x in v))


if __name__ == "__main__":
    main()
