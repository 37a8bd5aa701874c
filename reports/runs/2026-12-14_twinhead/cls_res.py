"""Experiment: does input resolution let a network read the shoulder's twin side?

    PYTHONPATH=. python reports/runs/2026-12-14_twinhead/cls_res.py OUT_DIR N_TRAIN N_TEST MINUTES

Renders N_TRAIN + N_TEST fresh 640x480 images (seed 8 800 001, the training randomization, the shipped model's
camera) and keeps two 128x128 views of each: (a) the network's input, the workspace crop of the metadata, and
(b) a fovea at full resolution (``armpose_ros.fovea.sample_fovea``, +-0.35 m) anchored at the middle of link 2
(between the joint 2 and joint 3 origins of the true pose, jittered by 3 cm per axis as a first stage's estimate
would be).  The same small CNN (the first stage's encoder, one block per stage, and the twin head's MLP) is
trained from scratch on each for MINUTES, and both are tested on the held-out images: is the twin side (joint 2
ahead of or behind vertical, ``training.network.twin_side_target``) read more often right from the fovea?
"""
import sys
import time
from multiprocessing import Pool
from pathlib import Path

import numpy as np

OUT, N_TRAIN, N_TEST, MINUTES = Path(sys.argv[1]), int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4])
SEED, SIZE, HALF = 8_800_001, 128, 0.35


def render(args):
    lo, hi = args
    from armpose_ros.fovea import FoveaSpec, FoveaView, sample_fovea
    from armpose_ros.metadata import ModelMetadata
    from armpose_ros.preprocess import crop_and_resize
    from training.evaluate import TestRenderer

    md = ModelMetadata.load("models/kr6r900sixx.json")
    R, cam = md.robot, md.camera
    spec = FoveaSpec(SIZE, HALF)
    ren = TestRenderer(md.tool.name, SEED)
    rng = np.random.default_rng(SEED + lo)
    a = np.empty((hi - lo, SIZE, SIZE, 3), np.uint8)
    f = np.empty_like(a)
    q = np.empty((hi - lo, 6))
    vis = np.empty((hi - lo, 7))
    for k, i in enumerate(range(lo, hi)):
        s = ren.make(i)
        q[k], vis[k] = s["q"], s["visibility"]
        a[k] = crop_and_resize(s["image"], md.input.crop, (SIZE, SIZE))
        T = R.link_frames(s["q"])
        mid = 0.5 * (T[3, :3, 3] + T[4, :3, 3]) + rng.normal(0, 0.03, 3)  # link_2, link_3 origins
        anchor = cam.to_camera(mid[None])[0]
        anchor[2] = max(anchor[2], 0.3)
        f[k] = sample_fovea(s["image"], cam, FoveaView.at(spec, anchor), SIZE)
    ren.close()
    return a, f, q, vis


def train_eval(x_tr, y_tr, x_te, minutes, seed=0):
    import torch
    import torch.nn as nn
    import torch.nn.functional as F

    from training.network import NetConfig, _encoder_stages
    from training.train import autocast, normalize, to_input

    torch.manual_seed(seed)
    torch.set_num_threads(2)
    cfg = NetConfig(input_size=SIZE, blocks=(1, 1, 1, 1, 1))
    stem, stages, widths = _encoder_stages(cfg)
    S = SIZE // 2 ** len(widths)
    net = nn.Sequential(stem, *stages, nn.Flatten(), nn.Linear(widths[-1] * S * S, 128), nn.GELU(), nn.Linear(128, 1))
    net = net.to(memory_format=torch.channels_last)
    opt = torch.optim.AdamW(net.parameters(), lr=2e-3, weight_decay=1e-4)
    X, Y = torch.from_numpy(x_tr), torch.from_numpy(y_tr.astype(np.float32))
    g = np.random.default_rng(seed)
    t0, step, budget = time.time(), 0, minutes * 60
    net.train()
    while time.time() - t0 < budget:
        frac = (time.time() - t0) / budget
        for pg in opt.param_groups:
            pg["lr"] = 2e-3 * min(1.0, frac / 0.05) * 0.5 * (1 + np.cos(np.pi * frac))
        b = torch.from_numpy(g.integers(0, len(X), 64))
        with autocast():
            z = net(normalize(to_input(X[b])).contiguous(memory_format=torch.channels_last))[:, 0].float()
        loss = F.binary_cross_entropy_with_logits(z, Y[b])
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
    net.eval()
    out = []
    with torch.no_grad():
        for i in range(0, len(x_te), 256):
            with autocast():
                out.append(torch.sigmoid(net(normalize(to_input(torch.from_numpy(x_te[i:i + 256]))))[:, 0].float()))
    return torch.cat(out).numpy(), step


if __name__ == "__main__":
    import torch

    from training.network import twin_side_target

    OUT.mkdir(parents=True, exist_ok=True)
    N = N_TRAIN + N_TEST
    t0 = time.time()
    cut = [(i, min(N, i + 500)) for i in range(0, N, 500)]
    with Pool(2) as pool:
        parts = pool.map(render, cut)
    a, f, q, vis = (np.concatenate([p[k] for p in parts]) for k in range(4))
    print(f"rendered {N} images in {time.time() - t0:.0f} s", flush=True)
    np.savez(OUT / "views_sample.npz", a=a[:16], f=f[:16])
    y = twin_side_target(torch.as_tensor(q[:, 1])).numpy()
    side = q[N_TRAIN:, 1] > -np.pi / 2
    margin = np.abs(q[N_TRAIN:, 1] + np.pi / 2) >= np.radians(10)
    l1 = vis[N_TRAIN:, 1]
    for name, x in (("workspace crop (the network's input)", a), ("link-2 fovea, full resolution", f)):
        t1 = time.time()
        p, steps = train_eval(x[:N_TRAIN], y[:N_TRAIN], x[N_TRAIN:], MINUTES)
        right = (p > 0.5) == side
        cells = "; ".join(f"link 1 {lo:.0%}-{hi:.0%}: {100 * right[margin & (l1 >= lo) & (l1 < hi)].mean():.1f} % "
                          f"({int((margin & (l1 >= lo) & (l1 < hi)).sum())})"
                          for lo, hi in ((0.2, 0.4), (0.4, 0.6), (0.6, 0.8), (0.9, 1.01)))
        dt = time.time() - t1
        print(f"{name}: {steps} steps in {dt / 60:.1f} min ({steps * 64 / dt:.0f} img/s); "
              f"twin side right on {100 * right[margin].mean():.1f} % of {int(margin.sum())} test images "
              f"(joint 2 >= 10 deg from vertical); {cells}", flush=True)
