"""The shoulder twin adjusted to the true pose's image: how much of the image still tells them apart.

`twin_pixels.py` counts the pixels the exact twin changes; a reader may instead see a twin moved a
little (joints adjusted to look like the image), so here each twin starts at
`RobotModel.shoulder_twin(q_true)` and Nelder-Mead (all six joints, 150 renders) minimizes the
pixels whose link label differs from the true pose's render, the scene held fixed. Images: seed
5 555 001's fresh renders (`../2026-12-14_tail/`), those the shipped model reads with joint 1 half
a turn off and as many of the rest (every k-th), to see whether the readers fail where the
adjusted twin is closest.

With OBJECTIVE ``colour`` the pixels whose colour changes by more than 8/255 are minimized instead
(what the image shows, shading and outline), and every row also holds the adjusted twin's
silhouette and colour counts.

Usage: PYTHONPATH=. python reports/runs/2026-12-14_limits/best_twin.py EST.npz PART NPARTS OUT.npz [OBJECTIVE]
"""

import sys

import numpy as np
from scipy.optimize import minimize

from armpose_ros.metadata import ModelMetadata
from training.evaluate import TestRenderer, angle_errors

sys.path.insert(0, __file__.rsplit("/", 1)[0])
from twin_pixels import capture_scenes, diff  # noqa: E402


def main(est: str, part: int, nparts: int, out: str, objective: str = "label"):
    md = ModelMetadata.load("models/kr6r900sixx.json")
    d = np.load(est)
    qt, qe = d["qt"], d["q-1"]
    wrong = np.flatnonzero(angle_errors(qe, qt)[:, 0] > 90)
    right = np.flatnonzero(angle_errors(qe, qt)[:, 0] <= 90)
    right = right[:: max(1, len(right) // len(wrong))][: len(wrong)]
    ids = np.concatenate([wrong, right])[part::nparts]
    ren = TestRenderer(md.tool.name, 5555001)
    gen, robot = ren.gen, md.robot
    render, grab = capture_scenes(gen)
    rows = []
    for i in ids:
        s = gen.make(int(i))
        cam, scene = grab["camera"], grab["scene"]
        frame = render(s["q"], cam, scene)
        k = {"label": 1, "colour": 2}[objective]

        def cost(q, cam=cam, scene=scene, frame=frame, k=k):
            return float(diff(frame, render(np.clip(q, robot.lower, robot.upper), cam, scene))[k])

        tw = robot.shoulder_twin(s["q"])
        if tw is None:
            continue
        c0 = cost(tw)
        simplex = tw + np.vstack([np.zeros(6), np.radians(3.0) * np.eye(6)])
        r = minimize(cost, tw, method="Nelder-Mead", options=dict(maxfev=150, initial_simplex=simplex))
        q1 = s["q"].copy()
        q1[0] += np.radians(1.5)
        c_t = cost(q1)
        adjusted = diff(frame, render(np.clip(r.x, robot.lower, robot.upper), cam, scene))
        rows.append((i, i in set(wrong), c0, r.fun, c_t, s["visibility"][1], *adjusted))
        print(rows[-1], flush=True)
    np.save(out, np.array(rows, dtype=float))


if __name__ == "__main__":
    main(sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), sys.argv[4], *sys.argv[5:])
