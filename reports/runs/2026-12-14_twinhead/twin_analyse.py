"""Reads twin_eval.py's npz: how often the fit lands on the shoulder's twin, how often the twin head reads the
side right, and what taking the head's side does to the joint 1-3 RMSE and the Table II cells.

    PYTHONPATH=. python reports/runs/2026-12-14_twinhead/twin_analyse.py NPZ METADATA_JSON [NPZ_BASELINE]

Correction rule: when the head's side disagrees with the fit's (joint 2 either side of vertical), the head is
confident (p < c or p > 1 - c) and the fit's joint 2 is at least 10 deg from vertical, take the fit's shoulder
twin and refine it locally on the same fused cloud (robust least squares, as the tail analysis did).
"""
import sys

import numpy as np
from scipy.optimize import least_squares

from armpose_ros.metadata import ModelMetadata
from training.evaluate import BINS, PAPER_TABLE_II, angle_errors

d = np.load(sys.argv[1])
md = ModelMetadata.load(sys.argv[2])
R, kp = md.robot, md.keypoints
qt, q, p, vis, P = d["qt"], d["q"], d["p"], d["vis"], d["P"]
N = len(qt)
V = np.radians(-90.0)


def rmse(e):
    return np.sqrt((e ** 2).mean(0))


def refine(q0, Pi):
    def f(x):
        return (R.pose_points(x, kp.P_initial, kp.labels) - Pi).ravel()
    return least_squares(f, q0, loss="soft_l1", f_scale=0.03, max_nfev=60, bounds=(R.lower - 0.2, R.upper + 0.2)).x


e0 = angle_errors(q, qt)
half = e0[:, 0] > 90
true_side = qt[:, 1] > V
margin = np.abs(qt[:, 1] - V) >= np.radians(10)
head_right = (p > 0.5) == true_side
fit_right = (q[:, 1] > V) == true_side
print(f"{N} images; fit: joint-1 half turns {half.sum()} ({100 * half.mean():.1f} %)")
print(f"twin side right (joint 2 >= 10 deg from vertical, {margin.sum()} images): "
      f"head {100 * head_right[margin].mean():.1f} %, fit {100 * fit_right[margin].mean():.1f} %")
print(f"  on the fit's half turns ({half.sum()}): head right on {head_right[half].sum()}")
l1 = vis[:, 1]
for name, (lo, hi) in BINS.items():
    s = margin & (l1 >= lo) & (l1 < hi)
    if s.any():
        print(f"  link 1 visibility {name}: {s.sum()} images, head {100 * head_right[s].mean():.1f} %, "
              f"fit {100 * fit_right[s].mean():.1f} %")
print(f"RMSE A1-A3 as fitted: {np.round(rmse(e0[:, :3]), 1)}")
for c in (0.5, 0.2, 0.1, 0.05):
    qc = q.copy()
    disagree = ((p > 0.5) != (q[:, 1] > V)) & ((p < c) | (p > 1 - c)) & (np.abs(q[:, 1] - V) >= np.radians(10))
    for i in np.flatnonzero(disagree):
        tw = R.shoulder_twin(q[i])
        if tw is not None:
            qc[i] = refine(np.clip(tw, R.lower, R.upper), P[i])
    e1 = angle_errors(qc, qt)
    h1 = e1[:, 0] > 90
    print(f"c={c}: swapped {disagree.sum()} (of them half turns {np.sum(disagree & half)}); half turns "
          f"{half.sum()} -> {h1.sum()}; RMSE A1-A3 {np.round(rmse(e0[:, :3]), 1)} -> {np.round(rmse(e1[:, :3]), 1)}")
    if c == 0.1:
        print("  Table II (RMSE deg, count; paper) as fitted -> with the head's side:")
        for link in (1, 2, 3):
            row = []
            for name, (lo, hi) in BINS.items():
                s = (vis[:, link] >= lo) & (vis[:, link] < hi)
                if s.any():
                    row.append(f"{name}: {rmse(e0[s, link - 1]):.1f} -> {rmse(e1[s, link - 1]):.1f} ({s.sum()}; "
                               f"{PAPER_TABLE_II[link].get(int(name)) if name.isdigit() else '-'})")
            print(f"   link {link}: " + "; ".join(row))
