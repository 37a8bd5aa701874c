"""Experiment: the first stage with a twin head (training.network NetConfig.twin_head), on fresh renders.

    PYTHONPATH=. python reports/runs/2026-12-14_twinhead/twin_eval.py CKPT BASE_MODEL_DIR OUT_DIR N SEED

Exports the checkpoint's first stage to ONNX beside the base model's fovea and metadata (in OUT_DIR/model), renders
N fresh 640x480 images of evaluation seed SEED, runs the runtime path (crop, onnxruntime, fovea, ``refine`` fit),
reads the twin head's probability from the same input with torch, and writes OUT_DIR/twin_eval_<SEED>_<N>.npz
(truth, visibility, estimates, twin probability, fused clouds).  ``twin_analyse.py`` reads it.
"""
import shutil
import sys
import time
from pathlib import Path

import numpy as np
import torch

from armpose_ros.inference import PerspectiveGeneratorRuntime
from armpose_ros.metadata import ModelMetadata
from training.evaluate import TestRenderer, make_fitters
from training.export import export_onnx
from training.network import NetConfig, build_network

ckpt, base, out = Path(sys.argv[1]), Path(sys.argv[2]), Path(sys.argv[3])
N, SEED = int(sys.argv[4]), int(sys.argv[5])
out.mkdir(parents=True, exist_ok=True)
mdir = out / "model"
if mdir.exists():
    shutil.rmtree(mdir)
shutil.copytree(base, mdir)
state = torch.load(ckpt, weights_only=False)
cfg = NetConfig.from_dict(state["cfg"])
net = build_network(cfg)
net.load_state_dict(state["net"])
net.eval()
md = ModelMetadata.load(mdir / "kr6r900sixx.json")
export_onnx(net, md, mdir)
rt = PerspectiveGeneratorRuntime(mdir / "kr6r900sixx.onnx")
fit = make_fitters(rt.metadata, calibrated=False)["refine"]
ren = TestRenderer(rt.metadata.tool.name, SEED)
torch.set_num_threads(2)
qt, vis, qh, pt, Ps = [], [], [], [], []
t0 = time.time()
for b0 in range(0, N, 16):
    ims, xs = [], []
    for i in range(b0, min(N, b0 + 16)):
        s = ren.make(i)
        qt.append(s["q"])
        vis.append(s["visibility"])
        ims.append(s["image"])
        xs.append(rt.preprocess(s["image"]))
    x = np.concatenate(xs)
    clouds = rt.run(x)
    with torch.no_grad():  # a network without the head: its clouds, and no probability (nan)
        c_t, p = net.forward_with_twin(torch.from_numpy(x)) if cfg.twin_head else (net(torch.from_numpy(x)), None)
    pt.extend(np.full(len(x), np.nan).tolist() if p is None else p.numpy().tolist())
    P = np.stack([fit.average_views(cc) for cc in clouds])
    if b0 == 0:
        P0 = np.stack([fit.average_views(cc) for cc in c_t.numpy()])
        print("torch vs onnx first-stage cloud, max |diff| (m):", float(np.abs(P0 - P).max()))
    if rt.fovea is not None:
        P = rt.fovea.refine(ims, P)[0]
    for k in range(len(xs)):
        qh.append(fit.fit(P[k], q_ref=None).q)
        Ps.append(P[k])
    if b0 % 160 == 0:
        print(f"{b0 + len(xs)} images, {time.time() - t0:.0f} s", flush=True)
ren.close()
np.savez(out / f"twin_eval_{SEED}_{N}.npz", qt=np.array(qt), vis=np.array(vis), q=np.array(qh), p=np.array(pt),
         P=np.array(Ps))
print(f"wrote {out / f'twin_eval_{SEED}_{N}.npz'} in {time.time() - t0:.0f} s")
