import numpy as np

from armpose_ros.metadata import ModelMetadata
from training.evaluate import TestRenderer, angle_errors

md = ModelMetadata.load("models/kr6r900sixx.json")
d = np.load("/work/scratch/s20/la_5555001_1000.npz")
qt, q = d["qt"], d["q-1"]
e = angle_errors(q, qt)
tail = np.flatnonzero(e[:, :3].max(1) > 30)
print("tail", len(tail))
ren = TestRenderer(md.tool.name, 5555001)


def iou(a, b):
    a, b = a > 0, b > 0
    return (a & b).sum() / max(1, (a | b).sum())


def lab(a, b):
    m = (a > 0) | (b > 0)
    return (a[m] == b[m]).mean()


rows = []
for i in tail[:40]:
    st = ren.make(int(i))
    sw = ren.make(int(i), q=q[i])
    qp = qt[i].copy()
    qp[0] += np.radians(10)
    sp = ren.make(int(i), q=qp)
    qp2 = qt[i].copy()
    qp2[2] += np.radians(10)
    sp2 = ren.make(int(i), q=qp2)
    rows.append(
        (
            iou(st["mask"], sw["mask"]),
            iou(st["mask"], sp["mask"]),
            iou(st["mask"], sp2["mask"]),
            lab(st["mask"], sw["mask"]),
            lab(st["mask"], sp["mask"]),
        )
    )
    print(
        i,
        e[i, :3].round(0),
        " IoU wrong {:.3f}  +10j1 {:.3f}  +10j3 {:.3f} | label agree wrong {:.3f} +10j1 {:.3f}".format(*rows[-1]),
        "vis",
        st["visibility"].round(2),
    )
r = np.array(rows)
print("median", np.median(r, 0).round(3), "frac wrong IoU > +10j1 IoU", (r[:, 0] > r[:, 1]).mean())
