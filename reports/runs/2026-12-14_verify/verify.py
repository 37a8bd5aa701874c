"""Experiment: tell the shoulder's twins apart by comparing the image with both hypotheses drawn.

The first stage has to make a global choice (which side of the arm faces the camera) and gets it
wrong in 5-7 % of images, though the twin changes thousands of pixels (`../2026-12-14_limits/`).
Here a small CNN gets the 128 px network input plus, for each of the two hypotheses (a pose near
the truth and its `RobotModel.shoulder_twin`), a map drawn without a renderer: surface samples of
the arm posed and projected into the calibrated camera's crop, z-buffered, each pixel holding its
link and the camera-frame normal's x and y. It answers which map matches: a local comparison.

    PYTHONPATH=. python reports/runs/2026-12-14_verify/verify.py maps FIRST_SHARD N_SHARDS SCRATCH
    PYTHONPATH=. python reports/runs/2026-12-14_verify/verify.py train MINUTES SCRATCH [INIT.pt LR]
    PYTHONPATH=. python reports/runs/2026-12-14_verify/verify.py test EST.npz SEED SCRATCH [CKPT.pt]

Training images: run s20's 150k renders (`/work/data/s20_train`, seed 0); test: the 1000 fresh
renders of seed 5 555 001 and the shipped model's estimates of them (`../2026-12-14_tail/`).
"""

import glob
import os
import sys
import time

import numpy as np

from armpose_ros.metadata import ModelMetadata
from armpose_ros.preprocess import crop_camera

SIZE = 128
NOISE_DEG = np.array([3.0, 3.0, 4.0, 10.0, 10.0, 15.0])  # about the first stage's error, joints 1-6
DATA = "/work/data/s20_train"


class Drawer:
    """Hypothesis maps (B, 3, SIZE, SIZE) uint8 from poses, with the calibrated camera only."""

    def __init__(self, md, per_link: int = 8000):
        from training.render import surface_samples
        from training.robot_mesh import kr6

        desc, tool, _ = kr6(md.tool.name)
        self.robot = md.robot
        S = surface_samples(desc, tool, per_link, seed=1)
        order = np.argsort(S.frame_index, kind="stable")
        self.points, self.normals, fi = S.points[order], S.normals[order], S.frame_index[order]
        self.link = (S.link[order] + 1).astype(np.uint8) * 30
        starts = np.searchsorted(fi, np.unique(fi))  # the points sorted by link frame: one slice each
        self.groups = [(fi[a], slice(a, b)) for a, b in zip(starts, [*starts[1:], len(fi)], strict=True)]
        cam = crop_camera(md.camera, md.input.crop, (SIZE, SIZE))
        self.K, self.T_cb = cam.K, cam.T_camera_base

    def __call__(self, qs) -> np.ndarray:
        qs = np.atleast_2d(qs)
        Tc = self.T_cb @ self.robot.link_frames(qs)  # (B, L, 4, 4): camera <- link
        out = np.zeros((len(qs), 3, SIZE, SIZE), np.uint8)
        P = len(self.points)
        for b in range(len(qs)):
            pc, nc = np.empty((P, 3)), np.empty((P, 3))
            for f, sl in self.groups:
                R, t = Tc[b, f, :3, :3], Tc[b, f, :3, 3]
                pc[sl] = self.points[sl] @ R.T + t
                nc[sl] = self.normals[sl] @ R.T
            z = pc[:, 2]
            facing = np.einsum("pi,pi->p", nc, pc) < 0
            u = np.floor(self.K[0, 0] * pc[:, 0] / z + self.K[0, 2]).astype(np.int64)
            v = np.floor(self.K[1, 1] * pc[:, 1] / z + self.K[1, 2]).astype(np.int64)
            ok = np.flatnonzero(facing & (z > 0.1) & (u >= 0) & (u < SIZE) & (v >= 0) & (v < SIZE))
            # z-buffer: one sort on (pixel, depth in mm), the first of each pixel is the nearest
            key = (v[ok] * SIZE + u[ok]) << 20 | np.minimum((z[ok] * 1000).astype(np.int64), (1 << 20) - 1)
            o = np.argsort(key)
            pix_sorted = key[o] >> 20
            first = np.r_[True, pix_sorted[1:] != pix_sorted[:-1]]
            sel, pix = ok[o[first]], pix_sorted[first]
            flat = out[b].reshape(3, -1)
            flat[0, pix] = self.link[sel]
            flat[1, pix] = np.clip(128 + 127 * nc[sel, 0], 0, 255).astype(np.uint8)
            flat[2, pix] = np.clip(128 + 127 * nc[sel, 1], 0, 255).astype(np.uint8)
        return out


def pair(drawer, robot, q, rng):
    """(maps of the near-truth pose, maps of its twin), or None without a twin."""
    qn = q + np.radians(NOISE_DEG) * rng.standard_normal(6)
    qn = np.clip(qn, robot.lower, robot.upper)
    tw = robot.shoulder_twin(qn)
    if tw is None:
        return None
    m = drawer(np.stack([qn, tw]))
    return m[0], m[1]


def cmd_maps(first: int, count: int, scratch: str):
    md = ModelMetadata.load("models/kr6r900sixx.json")
    drawer, robot = Drawer(md), md.robot
    rng = np.random.default_rng([22, first])
    ims, A, B, keep_vis = [], [], [], []
    t0 = time.time()
    for f in sorted(glob.glob(f"{DATA}/shard_*.npz"))[first : first + count]:
        with np.load(f) as z:
            d = {k: z[k] for k in ("images", "q", "visibility")}
        for k in range(len(d["q"])):
            pr = pair(drawer, robot, d["q"][k], rng)
            if pr is None:
                continue
            ims.append(d["images"][k])
            A.append(pr[0])
            B.append(pr[1])
            keep_vis.append(d["visibility"][k])
        print(f, len(ims), f"{time.time() - t0:.0f} s", flush=True)
    np.savez(
        f"{scratch}/verify_train_{first}.npz",
        images=np.stack(ims),
        A=np.stack(A),
        B=np.stack(B),
        vis=np.stack(keep_vis),
    )


def build():
    import torch.nn as nn

    def block(i, o, s):
        return [nn.Conv2d(i, o, 3, s, 1, bias=False), nn.BatchNorm2d(o), nn.ReLU(inplace=True)]

    layers = []
    for i, o, s in [
        (9, 32, 2),
        (32, 32, 1),
        (32, 64, 2),
        (64, 64, 1),
        (64, 128, 2),
        (128, 128, 1),
        (128, 256, 2),
        (256, 256, 1),
        (256, 256, 2),
    ]:
        layers += block(i, o, s)
    return nn.Sequential(*layers, nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(256, 1))


def to_input(images, A, B):
    import torch

    x = np.concatenate([images.transpose(0, 3, 1, 2), A, B], axis=1)
    return torch.from_numpy(x).float().div_(255.0).sub_(0.5).contiguous(memory_format=torch.channels_last)


def cmd_train(minutes: float, scratch: str, init: str | None = None, lr: float = 2e-3):
    import torch

    torch.manual_seed(0)
    files = sorted(glob.glob(f"{scratch}/verify_train_*.npz"))
    sizes = [len(np.load(f)["vis"]) for f in files]
    images = np.empty((sum(sizes), SIZE, SIZE, 3), np.uint8)
    A, B = (np.empty((sum(sizes), 3, SIZE, SIZE), np.uint8) for _ in range(2))
    for f, o, k in zip(files, np.cumsum([0, *sizes]), sizes, strict=False):  # filled in place: no copy
        with np.load(f) as d:
            images[o : o + k], A[o : o + k], B[o : o + k] = d["images"], d["A"], d["B"]
    n = len(images)
    n_val = 2000
    # validation: the same 2000 pairs of the first two map files whatever was added after them
    val = np.random.default_rng(0).permutation(sum(sizes[:2]))[:n_val]
    tr = np.setdiff1d(np.arange(n), val)
    net = build().to(memory_format=torch.channels_last)
    if init:
        net.load_state_dict(torch.load(init))
    opt = torch.optim.AdamW(net.parameters(), lr=lr, weight_decay=1e-4)
    bs = 64
    steps_est = int(minutes * 60 * 150 / bs)
    sched = torch.optim.lr_scheduler.OneCycleLR(opt, lr, total_steps=steps_est, pct_start=0.1)
    rng = np.random.default_rng(1)
    lossf = torch.nn.BCEWithLogitsLoss()
    t0, step, log = time.time(), 0, []

    def batch(ids):
        swap = rng.random(len(ids)) < 0.5
        a = np.where(swap[:, None, None, None], B[ids], A[ids])
        b = np.where(swap[:, None, None, None], A[ids], B[ids])
        return to_input(images[ids], a, b), torch.from_numpy((~swap).astype(np.float32))  # 1: first map is true

    def evaluate():
        net.eval()
        right = 0
        with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
            for s in range(0, n_val, 200):
                x, y = batch(val[s : s + 200])
                right += ((net(x)[:, 0].float() > 0) == (y > 0.5)).sum().item()
        net.train()
        return right / n_val

    while step < steps_est and time.time() - t0 < minutes * 60:
        for _ in range(0, len(tr) - bs + 1, bs):
            if step >= steps_est or time.time() - t0 > minutes * 60:
                break
            x, y = batch(tr[rng.integers(0, len(tr), bs)])
            with torch.autocast("cpu", dtype=torch.bfloat16):
                loss = lossf(net(x)[:, 0].float(), y)
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            step += 1
            if step % 300 == 0:
                acc = evaluate()
                el = time.time() - t0
                log.append((step, el, loss.item(), acc))
                print(
                    f"step {step} {el / 60:.1f} min {step * bs / el:.0f} img/s loss {loss.item():.3f} "
                    f"val acc {acc:.4f}",
                    flush=True,
                )
    print("final val acc", evaluate(), "steps", step, f"{(time.time() - t0) / 60:.1f} min")
    torch.save(net.state_dict(), f"{scratch}/verify{'_more' if init else ''}.pt")
    np.savetxt(
        f"{scratch}/verify{'_more' if init else ''}_log.csv",
        np.array(log),
        delimiter=",",
        header="step,seconds,loss,val_acc",
    )


def cmd_test(est: str, seed: int, scratch: str, ckpt: str = "verify.pt"):
    import torch

    from armpose_ros.preprocess import crop_and_resize
    from training.evaluate import TestRenderer, angle_errors

    md = ModelMetadata.load("models/kr6r900sixx.json")
    drawer, robot = Drawer(md), md.robot
    d = np.load(est)
    qt, qe, vis = d["qt"], d["q-1"], d["vis"]
    net = build().to(memory_format=torch.channels_last)
    net.load_state_dict(torch.load(f"{scratch}/{ckpt}"))
    net.eval()
    ren = TestRenderer(md.tool.name, seed)
    q_out, p_out = qe.copy(), np.full(len(qt), np.nan)
    for i in range(len(qt)):
        s = ren.make(i)
        assert np.allclose(s["q"], qt[i])
        tw = robot.shoulder_twin(qe[i])
        if tw is None:
            continue
        im = crop_and_resize(s["image"], md.input.crop, (SIZE, SIZE))
        m = drawer(np.stack([qe[i], tw]))
        with torch.no_grad():
            p = torch.sigmoid(net(to_input(im[None], m[None, 0], m[None, 1]))[0, 0]).item()
        p_out[i] = p
        if p < 0.5:
            q_out[i] = tw
    e0, e1 = angle_errors(qe, qt), angle_errors(q_out, qt)
    has = np.isfinite(p_out)
    fit_right = e0[:, 0] <= 90
    print(
        f"verifier right on {((p_out[has] >= 0.5) == fit_right[has]).mean():.1%} of {has.sum()}, the fit on "
        f"{fit_right[has].mean():.1%}; both wrong on {((p_out[has] >= 0.5) & ~fit_right[has]).sum()}"
    )
    for thr in (0.5, 0.3, 0.2, 0.1, 0.05):
        q_t = np.where(
            (has & (p_out < thr))[:, None],
            [robot.shoulder_twin(q) if h else q for q, h in zip(qe, has, strict=True)],
            qe,
        )
        e_t = angle_errors(q_t, qt)
        print(
            f"swap when p < {thr}: {(has & (p_out < thr)).sum()} swaps, half turns {(e_t[:, 0] > 90).sum()}, "
            f"RMSE j1-3 {np.round(np.sqrt((e_t[:, :3] ** 2).mean(0)), 1)}"
        )
    np.savez(f"{scratch}/{ckpt[:-3]}_test_{seed}.npz", q_out=q_out, p=p_out)
    cells = [
        ("all", np.ones(len(qt), bool)),
        ("link 1 20-40 %", (vis[:, 1] >= 0.2) & (vis[:, 1] < 0.4)),
        ("link 1 40-60 %", (vis[:, 1] >= 0.4) & (vis[:, 1] < 0.6)),
        ("link 1 60-80 %", (vis[:, 1] >= 0.6) & (vis[:, 1] < 0.8)),
        ("link 1 > 90 %", vis[:, 1] >= 0.9),
    ]
    print(f"{len(qt)} renders, twin within limits for {np.isfinite(p_out).sum()}; swapped {(p_out < 0.5).sum()}")
    for name, c in cells:
        r0 = np.sqrt((e0[c, :3] ** 2).mean(0))
        r1 = np.sqrt((e1[c, :3] ** 2).mean(0))
        print(
            f"{name:15s} n {c.sum():4d}  half turns {(e0[c, 0] > 90).sum():3d} -> {(e1[c, 0] > 90).sum():3d}"
            f"   RMSE j1-3 {np.round(r0, 1)} -> {np.round(r1, 1)}"
        )


if __name__ == "__main__":
    os.environ.setdefault("OMP_NUM_THREADS", "2")
    c = sys.argv[1]
    if c == "maps":
        cmd_maps(int(sys.argv[2]), int(sys.argv[3]), sys.argv[4])
    elif c == "train":
        cmd_train(float(sys.argv[2]), sys.argv[3], *sys.argv[4:5], *[float(a) for a in sys.argv[5:6]])
    else:
        cmd_test(sys.argv[2], int(sys.argv[3]), sys.argv[4], *sys.argv[5:6])
