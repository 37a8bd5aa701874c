import time

import numpy as np
from scipy.optimize import least_squares

from armpose_ros.fitting import camera_depth_metric
from armpose_ros.metadata import ModelMetadata
from training.evaluate import angle_errors

md = ModelMetadata.load("models/kr6r900sixx.json")
R = md.robot
kp = md.keypoints
d = np.load("/work/scratch/s20/la_5555001_1000.npz")
qt, q0s, vis, Ps = d["qt"], d["q-1"], d["vis"], d["P"]
N = len(qt)


def posed(q):
    return R.pose_points(q, kp.P_initial, kp.labels)


def refine(q, P, A, scale=0.03):
    def f(x):
        return ((posed(x) - P) @ A.T).ravel()
    r = least_squares(f, q, loss="soft_l1", f_scale=scale, max_nfev=60, bounds=(R.lower - 0.2, R.upper + 0.2))
    return r.x, r.cost


res = {}
for dw in (1.0, 0.3, 0.0):
    A = camera_depth_metric(md.camera.T_base_camera, dw)
    out = []
    t0 = time.time()
    for i in range(N):
        q0 = q0s[i]
        tw = R.shoulder_twin(q0)
        a, ca = refine(q0, Ps[i], A)
        if tw is None:
            out.append((q0, q0, ca, np.inf))
            continue
        b, cb = refine(np.clip(tw, R.lower, R.upper), Ps[i], A)
        out.append((q0, b, ca, cb))
    res[dw] = out
    q_pick = np.array([o[1] if o[3] < o[2] else o[0] for o in out])
    e0 = angle_errors(q0s, qt)
    e1 = angle_errors(q_pick, qt)
    flip_true = e0[:, 0] > 90
    switched = np.array([o[3] < o[2] for o in out])
    print(
        f"dw={dw}: {time.time() - t0:.0f}s switched {switched.sum()} "
        f"(of which were half-turns {np.sum(switched & flip_true)}), "
        f"half-turns before {flip_true.sum()} after {(e1[:, 0] > 90).sum()}; "
        f"RMSE j1-3 {np.sqrt((e0[:, :3] ** 2).mean(0)).round(1)} -> {np.sqrt((e1[:, :3] ** 2).mean(0)).round(1)}"
    )
    # cost ratio separability
    ratio = np.array([o[3] / max(o[2], 1e-12) for o in out])
    for thr in (0.8, 0.9, 1.0, 1.1, 1.25):
        print(
            "   ratio<",
            thr,
            "true flips caught",
            np.sum((ratio < thr) & flip_true),
            "false",
            np.sum((ratio < thr) & ~flip_true),
        )
