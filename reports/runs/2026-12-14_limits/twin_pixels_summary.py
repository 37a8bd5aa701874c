"""Summarize twin_pixels.py's outputs: per cell (the joint's link > 90 % visible, as in issue 5's
second acceptance point; and Table II's 30 / 50 / 70 % bins), the changed pixels of each twin against
those of the target-sized error.

Usage: PYTHONPATH=. python reports/runs/2026-12-14_limits/twin_pixels_summary.py A.npz [B.npz ...]
"""

import sys

import numpy as np

BINS = (
    ("> 90 %", 0.9, 1.0),
    ("30 % (20-40)", 0.2, 0.3999),
    ("50 % (40-60)", 0.4, 0.5999),
    ("70 % (60-80)", 0.6, 0.7999),
)
KINDS = ("silhouette", "link label", "colour > 8/255")


def load(paths):
    ds = [dict(np.load(p)) for p in paths]
    return {k: np.concatenate([d[k] for d in ds]) for k in ds[0]}


def main(paths):
    d = load(paths)
    n = len(d["q"])
    print(f"{n} renders; robot pixels median {np.median(d['robot_px']):.0f} of 640x480")
    for twin, joints in (("wrist", (3, 4, 5)), ("shoulder", (0, 1, 2))):
        ok = d[twin][:, 0] >= 0
        print(f"\n{twin} twin within the limits in {ok.mean():.1%} of renders")
        for j in joints:
            for name_bin, lo, hi in BINS:
                cell = ok & (d["vis"][:, j + 1] >= lo) & (d["vis"][:, j + 1] <= hi)  # vis column 0 is base_link
                if cell.sum() < 5:
                    continue
                t, e = d[twin][cell], d[f"target_j{j + 1}"][cell]
                print(f"  joint {j + 1}, link {j + 1} {name_bin} visible: {cell.sum()} renders")
                for k, name in enumerate(KINDS):
                    le = (t[:, k] <= e[:, k]).mean()
                    print(
                        f"    {name:15s} twin median {np.median(t[:, k]):7.0f} (p10 {np.percentile(t[:, k], 10):6.0f})"
                        f"   target-sized error median {np.median(e[:, k]):6.0f}   twin <= target: {le:.0%}"
                    )


if __name__ == "__main__":
    main(sys.argv[1:])
