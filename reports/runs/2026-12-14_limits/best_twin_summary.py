"""Summarize best_twin.py: pixels that tell the true pose from its (adjusted) twin.

Usage: python reports/runs/2026-12-14_limits/best_twin_summary.py A.npy [B.npy ...]
(the counts minimized: link labels, or colour for a run with OBJECTIVE colour)
"""

import sys

import numpy as np

r = np.concatenate([np.load(p) for p in sys.argv[1:]])
wrong, exact, adjusted, target, vis1 = r[:, 1] > 0, r[:, 2], r[:, 3], r[:, 4], r[:, 5]
print(f"{len(r)} renders: {wrong.sum()} read with joint 1 half a turn off, {(~wrong).sum()} read right")
print("medians (minimized kind, 640x480)   exact twin  adjusted twin  joint 1 + 1.5 deg  adjusted / 1.5 deg")
for name, c in (("read half a turn off", wrong), ("read right", ~wrong)):
    print(
        f"  {name:22s} {np.median(exact[c]):10.0f} {np.median(adjusted[c]):14.0f} {np.median(target[c]):18.0f}"
        f" {np.median(adjusted[c] / np.maximum(target[c], 1)):18.1f}"
    )
for name, c in (("link 1 < 40 % visible", vis1 < 0.4), ("link 1 >= 40 % visible", vis1 >= 0.4)):
    print(f"{name}: {c.sum()} renders, half turns among them {wrong[c].mean():.0%}")
    for nm, cc in (("read half a turn off", c & wrong), ("read right", c & ~wrong)):
        if cc.any():
            print(
                f"  {nm:22s} n {cc.sum():3d}  adjusted twin median {np.median(adjusted[cc]):6.0f}"
                f"  (p25 {np.percentile(adjusted[cc], 25):5.0f})  joint 1 + 1.5 deg median {np.median(target[cc]):5.0f}"
            )
if r.shape[1] > 6:
    sil, lab, col = r[:, 6], r[:, 7], r[:, 8]
    print("the adjusted twin against the truth, medians: silhouette / link label / colour pixels")
    for name, c in (("read half a turn off", wrong), ("read right", ~wrong)):
        print(f"  {name:22s} {np.median(sil[c]):6.0f} / {np.median(lab[c]):6.0f} / {np.median(col[c]):6.0f}")
