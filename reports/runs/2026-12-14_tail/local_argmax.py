"""Experiment: local soft-argmax (around the mode) instead of the full soft-argmax, on the shipped model."""

import sys
import time

import numpy as np
import onnx
import onnxruntime as ort

from armpose_ros.fovea import FoveaView, sample_fovea
from armpose_ros.inference import PerspectiveGeneratorRuntime
from armpose_ros.preprocess import normalize
from training.evaluate import TestRenderer, angle_errors, make_fitters, twin_resolved_errors

N = int(sys.argv[1])
SEED = int(sys.argv[2])
WS = [int(w) for w in sys.argv[3].split(",")]


def extra_session(path, names):
    m = onnx.load(path)
    for nm in names:
        m.graph.output.append(onnx.helper.make_tensor_value_info(nm, onnx.TensorProto.FLOAT, None))
    o = ort.SessionOptions()
    o.intra_op_num_threads = 2
    return ort.InferenceSession(m.SerializeToString(), o, providers=["CPUExecutionProvider"])


def local_expect(p, w, bin_px):
    """p (..., nb) -> expectation over the window of +-w bins around the argmax (w<0: full)."""
    if w < 0:
        return p @ bin_px
    k = p.argmax(-1)
    idx = np.arange(p.shape[-1])
    win = np.abs(idx - k[..., None]) <= w
    q = p * win
    return (q @ bin_px) / q.sum(-1), q.sum(-1)


rt = PerspectiveGeneratorRuntime("models/kr6r900sixx.onnx")
md = rt.metadata
names = ["/Softmax_output_0", "/Softmax_1_output_0", "/MatMul_output_0", "/MatMul_1_output_0"]
s1 = extra_session("models/kr6r900sixx.onnx", ["clouds"][:0] + names)
s2 = extra_session("models/kr6r900sixx_fovea.onnx", names)
nb = 256
bin_px = (np.arange(nb) + 0.5) / 2 - 0.5
fnb = 192
fbin = (np.arange(fnb) + 0.5) / 2 - 0.5
M = md.T_V @ md.camera.T_base_camera  # camera -> view
fitters = make_fitters(md)
fit = fitters["refine"]
ren = TestRenderer(md.tool.name, SEED)
res = {w: [] for w in WS}
Ps = []
qt, vis, fwin = [], [], {w: [] for w in WS}
t0 = time.time()
for i in range(N):
    s = ren.make(i)
    qt.append(s["q"])
    vis.append(s["visibility"])
    x = rt.preprocess(s["image"])
    clouds, px, py, u0, v0 = s1.run(["clouds"] + names, {s1.get_inputs()[0].name: x})
    clouds = clouds[0].astype(float)
    u0 = u0[0].astype(float)
    v0 = v0[0].astype(float)
    if i == 0:
        print("softmax shape", px.shape, "u shape", u0.shape, "check soft-argmax", np.abs(px[0] @ bin_px - u0).max())
    Xc = np.einsum("vji,vmj->vmi", M[:, :3, :3], clouds - M[:, None, :3, 3])  # camera frame per view
    for w in WS:
        if w < 0:
            u, v = u0, v0
        else:
            u, mu = local_expect(px[0].astype(float), w, bin_px)
            v, mv = local_expect(py[0].astype(float), w, bin_px)
        if i == 0 and w == WS[0]:
            # fit fx, cx from x/z = (u - cx)/fx using view 0
            A = np.c_[u0, np.ones_like(u0)]
            sol = np.linalg.lstsq(A, Xc[0, :, 0] / Xc[0, :, 2], rcond=None)
            print("lin fit resid", np.abs(A @ sol[0] - Xc[0, :, 0] / Xc[0, :, 2]).max())
            fx = 1 / sol[0][0]
            Ay = np.c_[v0, np.ones_like(v0)]
            soly = np.linalg.lstsq(Ay, Xc[0, :, 1] / Xc[0, :, 2], rcond=None)
            fy = 1 / soly[0][0]
            print("fx fy", fx, fy)
            globals().update(fx=fx, fy=fy)
        z = Xc[..., 2]
        Xn = Xc.copy()
        Xn[..., 0] = Xc[..., 0] + (u - u0)[None] / fx * z
        Xn[..., 1] = Xc[..., 1] + (v - v0)[None] / fy * z
        Cv = np.einsum("vij,vmj->vmi", M[:, :3, :3], Xn) + M[:, None, :3, 3]
        P = fit.average_views(Cv)
        # fovea
        fv = rt.fovea
        A = fv.anchors(P[None])[0]
        view = FoveaView.at(fv.spec, A)
        xf = normalize(sample_fovea(s["image"], md.camera, view, fv.spec.size), md.input.mean, md.input.std)
        uvdz, fpx, fpy, fu0, fv0 = s2.run(["uvdz"] + names, {s2.get_inputs()[0].name: xf})
        uvdz = uvdz[0].astype(float)
        if w >= 0:
            fu, _ = local_expect(fpx[0].astype(float), w, fbin)
            fvv, _ = local_expect(fpy[0].astype(float), w, fbin)
            # uvdz's pixel = soft-argmax (maybe scaled): shift by the difference
            uvdz[:, 0] += fu - fu0[0]
            uvdz[:, 1] += fvv - fv0[0]
        X = view.lift(uvdz[:, :2], uvdz[:, 2])
        T = md.camera.T_base_camera
        P = P.copy()
        P[fv.index] = X @ T[:3, :3].T + T[:3, 3]
        r = fit.fit(P, q_ref=None)
        Ps.append(P)
        res[w].append(r.q)
    if i % 200 == 0:
        print(i, time.time() - t0, flush=True)
qt = np.array(qt)
vis = np.array(vis)
np.savez(
    f"/work/scratch/s20/la_{SEED}_{N}.npz", qt=qt, vis=vis, P=np.array(Ps),
    **{f"q{w}": np.array(res[w]) for w in WS},
)
for w in WS:
    q = np.array(res[w])
    e = angle_errors(q, qt)
    et = twin_resolved_errors(md.robot, q, qt)
    print(
        f"w={w:3d} RMSE j1-3 {np.sqrt((e[:, :3] ** 2).mean(0)).round(2)} "
        f"wrist twin {np.sqrt((et[:, 3:] ** 2).mean(0)).round(2)} "
        f"MAE {e[:, :3].mean(0).round(2)} frac>15 {(e[:, :3] > 15).mean(0).round(3)}"
    )
    for b, (lo, hi) in {"30": (0.2, 0.4), "50": (0.4, 0.6), "70": (0.6, 0.8), ">90": (0.9, 1.01)}.items():
        row = []
        for j in range(6):
            sel = (vis[:, j + 1] >= lo) & (vis[:, j + 1] < hi)
            ee = (et if j >= 3 else e)[sel, j]
            row.append(f"{np.sqrt((ee**2).mean()) if sel.any() else float('nan'):6.1f}({sel.sum()})")
        print("   ", b, " ".join(row))
