"""Feasibility: a small CNN that reads the shoulder configuration (q2 > -90 deg) from the 128 px input."""

import math
import sys
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

from training.dataset import SyntheticDataset
from training.network import NetConfig, _encoder_stages

torch.set_num_threads(2)
MIN = float(sys.argv[1])
OUT = sys.argv[2]
ds = SyntheticDataset("/work/scratch/s20/cls_data")
imgs, qs, vis = [], [], []
for s in ds.iter_shards(["images", "q", "visibility"]):
    imgs.append(s["images"])
    qs.append(s["q"])
    vis.append(s["visibility"])
X = np.concatenate(imgs)
Q = np.concatenate(qs)
V = np.concatenate(vis)
y = (Q[:, 1] > -np.pi / 2).astype(np.float32)
print("images", X.shape, "class 1 share", y.mean())
nval = 2000
Xtr, ytr, Xva, yva, Vva = X[nval:], y[nval:], X[:nval], y[:nval], V[:nval]
mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)


def prep(xb):
    x = torch.from_numpy(xb).permute(0, 3, 1, 2).float().div_(255)
    return ((x - mean) / std).contiguous(memory_format=torch.channels_last)


class Cls(nn.Module):
    def __init__(self):
        super().__init__()
        cfg = NetConfig(widths=(24, 32, 64, 128, 192), blocks=(1, 1, 2, 2, 1))
        self.stem, self.stages, w = _encoder_stages(cfg)
        self.head = nn.Linear(w[-1], 1)

    def forward(self, x):
        f = self.stem(x)
        for s in self.stages:
            f = s(f)
        return self.head(f.mean((2, 3)))[:, 0]


net = Cls().to(memory_format=torch.channels_last)
print("params", sum(p.numel() for p in net.parameters()))
opt = torch.optim.AdamW(net.parameters(), lr=2e-3, weight_decay=1e-4)
B = 64
t0 = time.time()
step = 0
budget = MIN * 60
rng = np.random.default_rng(0)


def evaluate():
    net.eval()
    out = []
    with torch.no_grad(), torch.autocast("cpu", dtype=torch.bfloat16):
        for i in range(0, nval, 256):
            out.append(net(prep(Xva[i : i + 256])).float())
    net.train()
    p = torch.cat(out).numpy()
    acc = (p > 0) == (yva > 0.5)
    hard = Vva[:, 1] < 0.4
    return acc.mean(), acc[hard].mean(), hard.sum()


while time.time() - t0 < budget:
    perm = rng.permutation(len(Xtr))
    for i in range(0, len(perm) - B, B):
        frac = (time.time() - t0) / budget
        if frac >= 1:
            break
        lr = 2e-3 * min(1.0, step / 200) * 0.5 * (1 + math.cos(math.pi * min(frac, 1)))
        for g in opt.param_groups:
            g["lr"] = lr
        idx = perm[i : i + B]
        xb = prep(Xtr[idx])
        yb = torch.from_numpy(ytr[idx])
        with torch.autocast("cpu", dtype=torch.bfloat16):
            loss = F.binary_cross_entropy_with_logits(net(xb).float(), yb)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        if step % 300 == 0:
            a, ah, nh = evaluate()
            print(
                f"{(time.time() - t0) / 60:.1f} min step {step} loss {loss.item():.3f} val acc {a:.4f} "
                f"hard(link1 vis<0.4, n={nh}) {ah:.4f} {step * B / (time.time() - t0):.0f} img/s",
                flush=True,
            )
a, ah, nh = evaluate()
print("final val acc", a, "hard", ah)
torch.save(net.state_dict(), OUT)
