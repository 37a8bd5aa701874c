"""Shipped model vs another (p5: the documented command) on N fresh renders of one seed: RMSE ratio, paired bootstrap.

Run from the repository root (the output of the committed run is ``reproduction_check.txt``):

    python reports/runs/2026-12-13_ps/reproduction_check.py models/kr6r900sixx.onnx,<p5>/kr6r900sixx.onnx \
        3000 7000003

The per-image errors (models, N, 6) in degrees, wrist twin resolved, go to ``repro_<seed>_<N>.npy`` in the
working folder.
"""
import sys
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[3]))

from armpose_ros.estimator import Estimator  # noqa: E402
from training.evaluate import TestRenderer, twin_resolved_errors  # noqa: E402


def main() -> None:
    models = sys.argv[1].split(",")
    n, seed = int(sys.argv[2]), int(sys.argv[3])
    ests = [Estimator.load(m, threads=2) for m in models]
    for e in ests:
        e.track = False  # independent images
    r = TestRenderer("gripper", seed)
    Q, QT = [[] for _ in ests], []
    try:
        for i in range(n):
            s = r.make(i)
            QT.append(np.asarray(s["q"], float))
            for k, e in enumerate(ests):
                Q[k].append(e.estimate(s["image"]).q)
    finally:
        r.close()
    QT = np.array(QT)
    E = np.array([twin_resolved_errors(ests[0].robot, np.array(q), QT) for q in Q])
    np.save(f"repro_{seed}_{n}.npy", E)
    rng = np.random.default_rng(0)
    for k in range(1, len(models)):
        ratio = np.sqrt((E[k] ** 2).mean(0)) / np.sqrt((E[0] ** 2).mean(0))
        bs = []
        for _ in range(2000):
            i = rng.integers(0, n, n)
            bs.append(np.sqrt((E[k][i] ** 2).mean(0)) / np.sqrt((E[0][i] ** 2).mean(0)))
        lo, hi = np.percentile(bs, [2.5, 97.5], axis=0)
        print(models[k], "RMSE ratio", ratio.round(3), "95% CI lo", lo.round(3), "hi", hi.round(3))
    print("RMSE", [np.sqrt((e ** 2).mean(0)).round(2) for e in E])


if __name__ == "__main__":
    main()
