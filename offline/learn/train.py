"""Train the perspective generator on rendered shards, on the CPU.

Fast on this machine: the whole dataset lives in memory as uint8, batches are
augmented with torch ops in the training process, and the forward/backward pass
runs with channels_last, in bfloat16 autocast where the CPU computes bfloat16
natively (AMX or AVX512-BF16; fp32 elsewhere, see :func:`default_precision`).  Targets are ``P_ref`` at
the n viewpoints, computed once from the stored joint angles by kinematics.

    python -m offline.learn.train --data data/train --out runs/kr6 --epochs 20
"""
from __future__ import annotations

import argparse
import csv
import functools
import json
import math
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from armpose_ros.viewpoints import from_viewpoints, to_viewpoints
from offline.learn.network import (
    HEADS,
    LiftGeometry,
    NetConfig,
    PerspectiveGenerator,
    build_network,
    camera_depths,
    count_parameters,
    twin_side_target,
)

MEAN = (0.485, 0.456, 0.406)
STD = (0.229, 0.224, 0.225)
PRECISIONS = ("bf16", "fp32")


@functools.cache
def _cpuinfo() -> str:
    """/proc/cpuinfo, read once a process (the CPU does not change under it); empty where there is none."""
    try:
        return Path("/proc/cpuinfo").read_text()
    except OSError:
        return ""


def native_bf16(cpuinfo: str | None = None) -> bool:
    """Whether the CPU computes bfloat16 natively (``amx_bf16`` or ``avx512_bf16`` in /proc/cpuinfo's flags)."""
    if cpuinfo is None:
        cpuinfo = _cpuinfo()
    flags = set()
    for line in cpuinfo.splitlines():
        if line.startswith("flags"):
            flags.update(line.split(":", 1)[1].split())
    return bool(flags & {"amx_bf16", "avx512_bf16"})


def default_precision() -> str:
    """bf16 autocast where the CPU has it natively, else fp32: on an Intel Xeon with AMX bf16 trained a small CNN
    about 3x faster than fp32, while on an AMD EPYC (Zen 1, AVX2) autocast emulates bf16 and the shipped network
    trained at 3 images/s against 28 in fp32.  ``ARMPOSE_TRAIN_PRECISION=bf16|fp32`` overrides."""
    import os

    forced = os.environ.get("ARMPOSE_TRAIN_PRECISION", "").strip().lower()
    if forced:
        if forced not in PRECISIONS:
            raise ValueError(f"ARMPOSE_TRAIN_PRECISION must be one of {PRECISIONS}, got {forced!r}")
        return forced
    return "bf16" if native_bf16() else "fp32"


def autocast(precision: str | None = None):
    """The forward pass's autocast context for a training precision (a no-op for fp32; None: this CPU's default)."""
    precision = default_precision() if precision is None else precision
    if precision not in PRECISIONS:
        raise ValueError(f"precision must be one of {PRECISIONS}, got {precision!r}")
    return torch.autocast("cpu", dtype=torch.bfloat16, enabled=precision == "bf16")


@dataclass
class TrainConfig:
    epochs: int = 20
    batch: int = 64
    lr: float = 2e-3
    weight_decay: float = 1e-4
    val_fraction: float = 0.05
    seed: int = 0
    threads: int = 2
    augment: bool = True
    time_budget_min: float = 0.0  # > 0: train for this many minutes; the learning-rate schedule runs on time
    # image shift / scale augmentation (v0: 2 px, 3 %).  Off for the heatmap head: it reads pixels, and a
    # shifted image with an unshifted target teaches it to blur them; the renderer's camera jitter stays.
    shift_px: float = 0.0
    scale: float = 0.0
    # heatmap head: weight of the cross-entropy between each heatmap and the keypoint's true pixel (the image
    # evidence, through the per-image jittered camera), decayed linearly to 0 so the end of the run is the
    # 3-D loss alone.  A dense signal on every logit; the coordinate loss alone learns slowly.
    heatmap_weight: float = 0.1
    # hard examples: each image's 3-D loss weighted by (its loss / the batch mean) ** hard_weight (detached,
    # normalized to mean 1); 0 = plain mean.  The joint errors are a heavy tail of whole links read wrong.
    hard_weight: float = 0.0
    # twin head (NetConfig.twin_head): weight of the binary cross-entropy of the twin-side logit against
    # network.twin_side_target(joint 2), beside the clouds' loss (metres, about 0.05 after the first epoch)
    twin_weight: float = 0.1
    precision: str = field(default_factory=default_precision)  # bf16 autocast or fp32, see default_precision
    # torch.compile the training step's forward (and so its backward): 15 % more images a second on the shipped
    # network here (173 vs 150 img/s at batch 64, bf16), for about 30 s of compiling at the first step.  Off by
    # default so short runs and tests stay eager; the pipeline and the training commands turn it on.
    compile: bool = False


def compute_targets(model, T_V, P_initial, labels, q, chunk=2048) -> np.ndarray:
    """``P_ref`` at each viewpoint, (N, n, m, 3) float32, from joint angles by eq. (2)-(3)."""
    out = np.empty((len(q), len(T_V), len(P_initial), 3), np.float32)
    for i in range(0, len(q), chunk):
        out[i:i + chunk] = to_viewpoints(model.pose_points(q[i:i + chunk], P_initial, labels), T_V)
    return out


def augment(x: torch.Tensor, g: torch.Generator, shift_px: float = 0.0, scale: float = 0.0) -> torch.Tensor:
    """On-the-fly augmentation of a float batch in [0, 1], (B, 3, H, W), on top of the rendered randomization."""
    B, _, H, W = x.shape
    r = lambda *s: torch.rand(*s, generator=g)  # noqa: E731
    # colour: brightness, contrast, saturation, per-channel gain
    gray = x.mean(1, keepdim=True)
    x = gray + (x - gray) * (0.6 + 0.8 * r(B, 1, 1, 1))
    mean = x.mean((1, 2, 3), keepdim=True)
    x = mean + (x - mean) * (0.7 + 0.6 * r(B, 1, 1, 1))
    x = x * (0.75 + 0.5 * r(B, 1, 1, 1)) * (0.9 + 0.2 * r(B, 3, 1, 1))
    if shift_px > 0 or scale > 0:  # small shift and scale (calibration error beyond the renderer's jitter)
        theta = torch.zeros(B, 2, 3)
        s = 1 + scale * (2 * r(B) - 1)
        theta[:, 0, 0] = s
        theta[:, 1, 1] = s
        theta[:, :, 2] = (2 * r(B, 2) - 1) * (shift_px * 2 / W)
        grid = F.affine_grid(theta, x.shape, align_corners=False)
        x = F.grid_sample(x, grid, mode="bilinear", padding_mode="border", align_corners=False)
    # cutout: a random rectangle of random colour in half of the images (occlusions)
    for b in torch.nonzero(r(B) < 0.5).flatten().tolist():
        h, w = int(4 + r(1) * H * 0.3), int(4 + r(1) * W * 0.3)
        y0, x0 = int(r(1) * (H - h)), int(r(1) * (W - w))
        x[b, :, y0:y0 + h, x0:x0 + w] = r(3, 1, 1)
    x = x + torch.randn(x.shape, generator=g) * (0.03 * r(B, 1, 1, 1))
    return x.clamp_(0, 1)


def compiled(fn, enabled: bool, log=print):
    """``fn`` through ``torch.compile`` when ``enabled`` and inductor can build its CPU code (it needs a C++
    compiler: ``$CXX``, g++ or clang++); else ``fn`` itself, saying why.  ``ARMPOSE_TRAIN_COMPILE=0`` turns it off."""
    import os
    import shutil

    if not enabled:
        return fn
    if os.environ.get("ARMPOSE_TRAIN_COMPILE", "").strip() == "0":
        log("torch.compile off (ARMPOSE_TRAIN_COMPILE=0): training eager")
        return fn
    if not (os.environ.get("CXX") or shutil.which("g++") or shutil.which("clang++")):
        log("torch.compile off: no C++ compiler ($CXX, g++ or clang++) for inductor's CPU code; training eager")
        return fn
    return torch.compile(fn)


def to_input(images_u8: torch.Tensor) -> torch.Tensor:
    """(B, H, W, 3) uint8 -> (B, 3, H, W) float in [0, 1], channels_last."""
    return images_u8.permute(0, 3, 1, 2).float().div_(255).contiguous(memory_format=torch.channels_last)


def normalize(x: torch.Tensor) -> torch.Tensor:
    m = torch.tensor(MEAN).view(1, 3, 1, 1)
    s = torch.tensor(STD).view(1, 3, 1, 1)
    return (x - m) / s


def body(net):
    """The network's forward up to its output scaling (the regression head's normalized clouds; else the clouds)."""
    return net.forward_normalized if isinstance(net, PerspectiveGenerator) else net


def predict(net, x: torch.Tensor, precision: str | None = None, forward=None) -> torch.Tensor:
    """Clouds in metres (float32) from a normalized batch, the network body (``forward``, default
    :func:`body`: e.g. its compiled form) in ``precision``."""
    with autocast(precision):
        out = (forward or body(net))(x).float()
    return out * net.out_std + net.out_mean if isinstance(net, PerspectiveGenerator) else out


def lift_geometry(info: dict, T_V: np.ndarray, targets: np.ndarray) -> LiftGeometry:
    """The heatmap head's fixed geometry: the dataset's (un-jittered) input camera, ``T_V``, mean keypoint depths."""
    from armpose_ros.camera import CameraModel

    cam = CameraModel.from_dict(info["render_camera"], source="dataset manifest render_camera")
    P_base = from_viewpoints(targets[:4000, :1], T_V[:1])[:, 0]
    z = camera_depths(P_base, cam.T_base_camera).mean(0)
    return LiftGeometry(cam.K, cam.T_base_camera, T_V, z)


def image_targets(targets: np.ndarray, T_V: np.ndarray, K: np.ndarray, T_base_camera: np.ndarray) -> np.ndarray:
    """Pixels (N, m, 2) of the keypoints in each training image, through that image's (jittered) camera."""
    P = from_viewpoints(targets[:, :1], T_V[:1])[:, 0].astype(np.float64)  # (N, m, 3) base frame
    T = np.linalg.inv(T_base_camera)
    X = np.einsum("nij,nmj->nmi", T[:, :3, :3], P) + T[:, None, :3, 3]
    uvw = np.einsum("nij,nmj->nmi", K, X)
    return (uvw[..., :2] / uvw[..., 2:3]).astype(np.float32)


def split_indices(n: int, cfg: TrainConfig) -> tuple[np.ndarray, np.ndarray, np.random.Generator]:
    """(validation indices, training indices, the run's generator): a fixed split from the seed."""
    rng = np.random.default_rng(cfg.seed)
    perm = rng.permutation(n)
    n_val = max(1, int(n * cfg.val_fraction))
    return np.sort(perm[:n_val]), perm[n_val:], rng


def resume_from(ckpt: Path, net, opt, log=print) -> tuple[int, float, float]:
    """Load ``last.pt`` into net and optimizer: (first epoch to run, best validation error, elapsed seconds)."""
    state = torch.load(ckpt, weights_only=False)
    net.load_state_dict(state["net"])
    opt.load_state_dict(state["opt"])
    log(f"resumed from {ckpt} at epoch {state['epoch'] + 1}")
    return state["epoch"] + 1, state["best"], state.get("elapsed_s", 0.0)


def write_csv_row(path: Path, row: dict, fresh: bool) -> None:
    """Append a row to the run's CSV log; ``fresh``: start the file (with its header)."""
    with path.open("w" if fresh else "a", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(row))
        if fresh:
            w.writeheader()
        w.writerow(row)


def save_checkpoints(out_dir: Path, net, opt, epoch: int, best: float, improved: bool, elapsed_s: float,
                     extra: dict) -> None:
    """``best.pt`` (weights + ``extra``) when the validation improved, and ``last.pt`` (all to resume) always."""
    if improved:
        torch.save({"net": net.state_dict(), **extra}, out_dir / "best.pt")
    torch.save({"net": net.state_dict(), "opt": opt.state_dict(), "epoch": epoch, "best": best,
                "elapsed_s": elapsed_s, **extra}, out_dir / "last.pt")


@dataclass
class Run:
    """The bookkeeping a training loop shares: schedule over steps or wall time, resume point, CSV log."""

    steps_per_epoch: int
    total_steps: int
    budget_s: float
    sched: Schedule
    start_epoch: int
    best: float
    csv_path: Path
    new_csv: bool
    g: torch.Generator
    t_start: float
    step_count: int
    max_epochs: int

    @staticmethod
    def start(net, opt, cfg: TrainConfig, out_dir: Path, n_train: int, resume: bool, log=print) -> Run:
        """Warm-up then cosine decay on the fraction of the run done (steps, or wall time with a time budget);
        with ``resume``, continue from ``out_dir/last.pt`` (weights, optimizer, epoch, elapsed time)."""
        steps = n_train // cfg.batch
        if steps == 0:
            raise ValueError(f"{n_train} training images are fewer than one batch of {cfg.batch}: render more "
                             "or train with a smaller --batch")
        start_epoch, best, elapsed_before = 0, math.inf, 0.0
        ckpt = out_dir / "last.pt"
        if resume and ckpt.is_file():
            start_epoch, best, elapsed_before = resume_from(ckpt, net, opt, log)
        csv_path = out_dir / "log.csv"
        budget_s = cfg.time_budget_min * 60.0
        return Run(steps, steps * cfg.epochs, budget_s, Schedule(cfg.lr), start_epoch, best, csv_path,
                   not (resume and csv_path.is_file()), torch.Generator().manual_seed(cfg.seed + start_epoch),
                   time.time() - elapsed_before, start_epoch * steps, cfg.epochs if not budget_s else 10_000)

    def fraction(self) -> float:
        return (time.time() - self.t_start) / self.budget_s if self.budget_s else self.step_count / self.total_steps

    def fresh_csv(self, epoch: int) -> bool:
        return self.new_csv and epoch == self.start_epoch


def train(images: np.ndarray, targets: np.ndarray, net_cfg: NetConfig, cfg: TrainConfig, out_dir: Path,
          resume: bool = False, log=print, geometry: LiftGeometry | None = None, uv_targets: np.ndarray | None = None,
          init: Path | None = None, q: np.ndarray | None = None):
    """Train into ``out_dir``; ``resume`` continues its ``last.pt``, ``init`` (a checkpoint of the same network)
    starts from those weights with a fresh optimizer and schedule (a warm restart; ignored when resuming).
    ``q`` (N, dof): the joint angles, which the twin head (``net_cfg.twin_head``) needs for its labels."""
    from tqdm import tqdm

    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    out_dir.mkdir(parents=True, exist_ok=True)
    val_idx, train_idx, rng = split_indices(len(images), cfg)
    n_val = len(val_idx)
    imgs = torch.from_numpy(images)
    tgt = torch.from_numpy(targets)
    uvt = None if uv_targets is None else torch.from_numpy(uv_targets)
    if net_cfg.twin_head and (q is None or uvt is None):
        raise ValueError("the twin head needs the joint angles (q) and the pixel targets (uv_targets)")
    twin_t = None
    if net_cfg.twin_head:
        twin_t = twin_side_target(torch.as_tensor(np.asarray(q)[:, 1], dtype=torch.float32))
    mean = tgt[train_idx].mean(0)
    std = tgt[train_idx].std(0).clamp_min(1e-3)
    if net_cfg.head != "regression" and geometry is None:
        raise ValueError(f"the {net_cfg.head} head needs the camera geometry (train.lift_geometry)")
    net = build_network(net_cfg, geometry, mean, std).to(memory_format=torch.channels_last)
    warm_start(net, init, log)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    run = Run.start(net, opt, cfg, out_dir, len(train_idx), resume, log)
    steps_per_epoch, best = run.steps_per_epoch, run.best
    log(f"{count_parameters(net) / 1e6:.2f} M parameters; {len(train_idx)} train / {n_val} val images; "
        f"{steps_per_epoch} steps per epoch; {cfg.precision}")
    g, done = run.g, False
    with_logits = uvt is not None and hasattr(net, "forward_with_logits")
    step_fn = compiled(net.forward_with_logits if with_logits else body(net), cfg.compile, log)
    for epoch in range(run.start_epoch, run.max_epochs):
        net.train()
        order = torch.from_numpy(rng.permutation(train_idx))
        t0, running = time.time(), 0.0
        bar = tqdm(range(steps_per_epoch), desc=f"epoch {epoch + 1}/{cfg.epochs}", leave=False, mininterval=5)
        for step in bar:
            b = order[step * cfg.batch:(step + 1) * cfg.batch]
            x = to_input(imgs[b])
            if cfg.augment:
                x = augment(x, g, cfg.shift_px, cfg.scale)
            y = tgt[b]
            frac = run.fraction()
            w_hm = cfg.heatmap_weight * max(0.0, 1.0 - frac)
            if with_logits:
                with autocast(cfg.precision):
                    pred, logits = step_fn(normalize(x))
                loss = point_loss(pred, y, cfg.hard_weight)  # metres; L1 beyond 1 cm
                if w_hm > 0:
                    loss = loss + w_hm * net.heatmap_loss(logits, uvt[b])
                if twin_t is not None:
                    loss = loss + cfg.twin_weight * F.binary_cross_entropy_with_logits(logits[2], twin_t[b])
            else:
                pred = predict(net, normalize(x), cfg.precision, step_fn)
                loss = point_loss(pred, y, cfg.hard_weight)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            run.sched.apply(opt, frac)
            opt.step()
            run.step_count += 1
            running += F.smooth_l1_loss(pred.detach(), y, beta=0.01).item()
            if frac >= 1.0:
                done = True
                break
            if step % 20 == 0:
                bar.set_postfix(loss=f"{running / (step + 1) * 1000:.1f}mm")
        dt = time.time() - t0
        n_steps = step + 1
        val_mm = evaluate(net, imgs[val_idx], tgt[val_idx], precision=cfg.precision) * 1000
        row = {"epoch": epoch + 1, "train_loss_mm": running / n_steps * 1000, "val_error_mm": val_mm,
               "lr": opt.param_groups[0]["lr"], "epoch_s": dt, "img_per_s": n_steps * cfg.batch / dt,
               "elapsed_min": (time.time() - run.t_start) / 60}
        if twin_t is not None:
            q2v = torch.as_tensor(np.asarray(q)[val_idx, 1], dtype=torch.float32)
            row["twin_val_acc"] = twin_accuracy(net, imgs[val_idx], q2v, precision=cfg.precision)
        write_csv_row(run.csv_path, row, fresh=run.fresh_csv(epoch))
        log(f"epoch {epoch + 1}: train {row['train_loss_mm']:.1f} mm, val {val_mm:.1f} mm mean point error, "
            + (f"twin side right on {100 * row['twin_val_acc']:.1f} % of val, " if "twin_val_acc" in row else "")
            + f"{row['img_per_s']:.0f} img/s")
        improved = val_mm < best
        best = min(best, val_mm)
        save_checkpoints(out_dir, net, opt, epoch, best, improved, time.time() - run.t_start,
                         {"cfg": net_cfg.to_dict()})
        plot_curves(run.csv_path, out_dir / "curves.png")
        if done:
            log(f"schedule finished after epoch {epoch + 1} ({(time.time() - run.t_start) / 60:.1f} min)")
            break
    state = torch.load(out_dir / "best.pt", weights_only=False)
    net.load_state_dict(state["net"])
    return net.eval()


def warm_start(net, init: Path | None, log=print) -> None:
    """``--init``: load a checkpoint's weights (``{"net": state_dict}``, best.pt or an exported run's .pt) into
    ``net``; the optimizer and schedule start fresh.  Nothing when ``init`` is None."""
    if init is not None:
        missing, unexpected = net.load_state_dict(torch.load(init, weights_only=False)["net"], strict=False)
        new = [k for k in missing if not k.startswith("twin.")]
        if new or unexpected:
            raise RuntimeError(f"{init} is not a checkpoint of this network: missing {new}, unexpected {unexpected}")
        log(f"weights from {init}" + (" (a new twin head)" if missing else ""))


def point_loss(pred: torch.Tensor, y: torch.Tensor, hard_weight: float = 0.0) -> torch.Tensor:
    """Smooth L1 (m; L1 beyond 1 cm) of the viewpoint clouds; with ``hard_weight`` > 0 each image's share is
    weighted by (its loss / the batch mean) ** hard_weight, detached and normalized to mean 1."""
    if hard_weight <= 0:
        return F.smooth_l1_loss(pred, y, beta=0.01)
    per = F.smooth_l1_loss(pred, y, beta=0.01, reduction="none").flatten(1).mean(1)
    w = (per.detach() / per.detach().mean().clamp_min(1e-12)) ** hard_weight
    return (per * (w / w.mean())).mean()


class Schedule:
    """Learning rate from the fraction of the run done: linear warm-up (5 %), then cosine to 1 % of the peak."""

    def __init__(self, peak: float, warmup: float = 0.05, floor: float = 0.01):
        self.peak, self.warmup, self.floor = peak, warmup, floor

    def lr(self, frac: float) -> float:
        frac = min(max(frac, 0.0), 1.0)
        if frac < self.warmup:
            return self.peak * (0.1 + 0.9 * frac / self.warmup)
        c = 0.5 * (1 + math.cos(math.pi * (frac - self.warmup) / (1 - self.warmup)))
        return self.peak * (self.floor + (1 - self.floor) * c)

    def apply(self, opt, frac: float) -> None:
        for gr in opt.param_groups:
            gr["lr"] = self.lr(frac)


@torch.no_grad()
def evaluate(net, images: torch.Tensor, targets: torch.Tensor, batch: int = 256,
             precision: str | None = None) -> float:
    """Mean point distance (m) over a set."""
    net.eval()
    err, n = 0.0, 0
    for i in range(0, len(images), batch):
        p = predict(net, normalize(to_input(images[i:i + batch])), precision)
        err += (p - targets[i:i + batch]).norm(dim=-1).mean((1, 2)).sum().item()
        n += len(p)
    return err / n


@torch.no_grad()
def twin_accuracy(net, images: torch.Tensor, q2: torch.Tensor, batch: int = 256, precision: str | None = None,
                  margin_deg: float = 10.0) -> float:
    """Share of images whose twin side (``forward_with_twin``) is read right, of those with joint 2 at least
    ``margin_deg`` from vertical (nearer, the label is soft and the twins differ in joints 1 and 3 anyway)."""
    net.eval()
    keep = (q2 + np.pi / 2).abs() >= np.radians(margin_deg)
    right, n = 0, 0
    for i in range(0, len(images), batch):
        k = keep[i:i + batch]
        with autocast(precision):
            _, p = net.forward_with_twin(normalize(to_input(images[i:i + batch])))
        right += ((p > 0.5) == (twin_side_target(q2[i:i + batch]) > 0.5))[k].sum().item()
        n += int(k.sum())
    return right / max(n, 1)


def plot_curves(csv_path: Path, png: Path, train_label: str = "train loss (smooth L1, mm)") -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(csv.DictReader(csv_path.open()))
    if not rows:
        return
    ep = [int(r["epoch"]) for r in rows]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(ep, [float(r["train_loss_mm"]) for r in rows], label=train_label)
    ax.plot(ep, [float(r["val_error_mm"]) for r in rows], label="validation mean point error (mm)")
    ax.set_xlabel("epoch")
    ax.set_yscale("log")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)


# glibc serves every allocation above 32 MB (the heatmap batches) with a fresh mmap, so each training
# step page-faults ~1 GB/s and half the CPU time went to the kernel; keeping big blocks in the heap made
# training 1.5x faster here.  These must be set before the process starts, hence the re-exec.
MALLOC_ENV = {"MALLOC_MMAP_MAX_": "0", "MALLOC_TRIM_THRESHOLD_": str(100 * 2 ** 30), "MALLOC_TOP_PAD_": str(2 ** 30)}


def reexec_with_malloc_env(module: str, argv=None) -> None:
    """Restart ``python -m module`` with :data:`MALLOC_ENV` unless it is set (a no-op on a second pass)."""
    import os
    import sys

    if all(os.environ.get(k) == v for k, v in MALLOC_ENV.items()) or os.environ.get("ARMPOSE_NO_REEXEC"):
        return
    args = sys.argv[1:] if argv is None else list(argv)
    os.execve(sys.executable, [sys.executable, "-m", module, *args], {**os.environ, **MALLOC_ENV})


def main(argv=None):
    reexec_with_malloc_env("offline.learn.train", argv)
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, type=Path, help="dataset folder written by offline.sim.datagen")
    p.add_argument("--out", required=True, type=Path, help="run folder: checkpoints, log.csv, curves.png")
    p.add_argument("--keypoints", type=Path, help="keypoint selection JSON (default: models/keypoints_<tool>.json)")
    p.add_argument("--epochs", type=int, default=TrainConfig.epochs)
    p.add_argument("--batch", type=int, default=TrainConfig.batch)
    p.add_argument("--lr", type=float, default=TrainConfig.lr)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--time-budget-min", type=float, default=0.0)
    p.add_argument("--resume", action="store_true")
    p.add_argument("--head", default=NetConfig.head, choices=HEADS)
    p.add_argument("--init", type=Path, default=None,
                   help="start from this checkpoint's weights (best.pt or <name>.pt) with a fresh schedule")
    p.add_argument("--hard-weight", type=float, default=TrainConfig.hard_weight,
                   help="weight each image's loss by (loss / batch mean) ** this (0: plain mean)")
    p.add_argument("--no-compile", action="store_true", help="train eager, without torch.compile")
    p.add_argument("--twin-head", action="store_true",
                   help="coord head: also learn which shoulder twin the image shows (NetConfig.twin_head)")
    p.add_argument("--twin-weight", type=float, default=TrainConfig.twin_weight)
    a = p.parse_args(argv)
    images, q, info = load_training_arrays(a.data)
    net_cfg, model, T_V, P_initial, labels = setup_targets(info, a.keypoints)
    targets = compute_targets(model, T_V, P_initial, labels, q)
    from dataclasses import replace
    net_cfg = replace(net_cfg, head=a.head, twin_head=a.twin_head)
    cfg = TrainConfig(epochs=a.epochs, batch=a.batch, lr=a.lr, seed=a.seed, threads=a.threads,
                      time_budget_min=a.time_budget_min, hard_weight=a.hard_weight, compile=not a.no_compile,
                      twin_weight=a.twin_weight)
    t = time.time()
    lab = load_labels(a.data)
    uv = image_targets(targets, T_V, lab["K"], lab["T_base_camera"])
    train(images, targets, net_cfg, cfg, a.out, resume=a.resume, geometry=lift_geometry(info, T_V, targets),
          uv_targets=uv, init=a.init, q=q)
    (a.out / "train_info.json").write_text(json.dumps({"train_seconds": time.time() - t, "config": cfg.__dict__,
                                                       "net": net_cfg.to_dict(), "data": str(a.data),
                                                       "init": None if a.init is None else str(a.init)}, indent=1))


def load_training_arrays(root) -> tuple[np.ndarray, np.ndarray, dict]:
    """All images (N, H, W, 3) uint8 and joint angles (N, 6) of a dataset, in memory, plus its manifest."""
    from offline.sim.dataset import SyntheticDataset

    ds = SyntheticDataset(root)
    W, H = ds.image_size
    images = np.empty((len(ds), H, W, 3), np.uint8)
    for k, sh in enumerate(ds.iter_shards(["images"])):
        s0 = int(ds.starts[k])
        images[s0:s0 + len(sh["images"])] = sh["images"]
    q = ds.labels()["q"]
    info = dict(ds.manifest)
    info["image_size"] = W
    return images, q, info


def load_labels(root) -> dict:
    """Per-image label arrays (q, visibility, the jittered camera K and T_base_camera, ...)."""
    from offline.sim.dataset import SyntheticDataset

    return SyntheticDataset(root).labels()


def setup_targets(info: dict, keypoints_path: Path | None):
    """Kinematics, viewpoints and keypoints for the dataset's tool."""
    from armpose_ros.paths import SOURCE_ROOT
    from armpose_ros.viewpoints import default_viewpoints, stack_T_V
    from offline.sim.robot_mesh import kr6

    tool = info.get("tool", "gripper")
    desc, _tool, cloud = kr6(tool)
    kp_path = keypoints_path or SOURCE_ROOT / "models" / f"keypoints_{tool}.json"
    sel = json.loads(Path(kp_path).read_text())
    idx = np.asarray(sel["source_index"])
    T_V = stack_T_V(default_viewpoints(4))
    net_cfg = NetConfig(input_size=int(info["image_size"]), n_points=len(idx))
    return net_cfg, desc.model, T_V, cloud.P_initial[idx], cloud.labels[idx]


if __name__ == "__main__":
    main()
