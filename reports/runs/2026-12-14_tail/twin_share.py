import numpy as np

from armpose_ros.metadata import ModelMetadata
from training.evaluate import angle_errors, monitor_errors

md = ModelMetadata.load("models/kr6r900sixx.json")
d = np.load("/work/scratch/s20/la_5555001_1000.npz")
qt, q, vis = d["qt"], d["q-1"], d["vis"]
e = angle_errors(q, qt)
em = monitor_errors(md.robot, q, qt)
for b, (lo, hi) in {"30": (0.2, 0.4), "50": (0.4, 0.6), "70": (0.6, 0.8), ">90": (0.9, 1.01)}.items():
    row = []
    for j in range(3):
        sel = (vis[:, j + 1] >= lo) & (vis[:, j + 1] < hi)
        tw = sel & (e[:, 0] > 90)
        row.append(
            f"j{j + 1} n={sel.sum()} raw {np.sqrt((e[sel, j] ** 2).mean()):.1f} "
            f"twin-resolved {np.sqrt((em[sel, j] ** 2).mean()):.1f} "
            f"half-turn share {tw.sum() / max(1, sel.sum()):.3f}"
        )
    print(b, " | ".join(row))
print(
    "overall raw",
    np.sqrt((e[:, :3] ** 2).mean(0)).round(1),
    "twin resolved",
    np.sqrt((em[:, :3] ** 2).mean(0)).round(1),
    "j1>90 share",
    (e[:, 0] > 90).mean(),
)
