"""Train the wrist fovea's network (:class:`offline.learn.network.FoveaNet`) on a fovea dataset, on the CPU.

The data comes from ``offline.sim.datagen`` with ``fovea.enabled`` (each image is the fovea of a
rendered scene, looking at the wrist from an anchor with the first stage's error, see
:mod:`armpose_ros.fovea`).  Targets, per keypoint of the fovea's links: its pixel in the fovea
(cross-entropy on the column and row distributions, like the coord head) and its depth offset
from the anchor (smooth L1), all through the *calibrated* camera, which is what the run time
lifts with.  Validation reports the 3-D error of the lifted points (mm) and the pixel error.

    python -m offline.learn.train_fovea --data data/fovea --out runs/fovea --time-budget-min 30
"""
from __future__ import annotations

import argparse
import csv
import json
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from armpose_ros.camera import CameraModel
from armpose_ros.fovea import FoveaSpec
from offline.learn.network import FoveaNet, NetConfig, count_parameters
from offline.learn.train import (
    Run,
    TrainConfig,
    augment,
    autocast,
    compiled,
    load_training_arrays,
    normalize,
    reexec_with_malloc_env,
    save_checkpoints,
    setup_targets,
    split_indices,
    to_input,
    warm_start,
    write_csv_row,
)

DEPTH_WEIGHT = 0.5  # loss units per cm of depth-offset error, beside the pixel cross-entropies (nats)


def fovea_net_config(spec: FoveaSpec, n_points: int, stride: int = 8) -> NetConfig:
    """The fovea network's shape: the first stage's, a little narrower at depth (6.5 MB of ONNX instead of 10.4);
    ``stride``: of the feature map the coordinate head reads (8, or 4 for finer detail at more cost)."""
    return NetConfig(input_size=spec.size, n_views=1, n_points=n_points, widths=(32, 48, 96, 128, 192),
                     heatmap_stride=stride)


def fovea_points(info: dict, keypoints_path: Path | None):
    """The keypoints the fovea refines: (indices into the keypoint list, their home points, labels), and the spec."""
    _cfg, model, _T_V, P_initial, labels = setup_targets({"image_size": info["image"]["width"], **info},
                                                         keypoints_path)
    fv = info["config"]["fovea"]
    spec = FoveaSpec.from_dict(fv)
    sel = np.flatnonzero(np.isin(labels, [model.link_index[n] for n in spec.links]))
    return spec, model, sel, P_initial[sel], labels[sel]


def fovea_targets(model, P_initial, labels, q, R, z0, camera: CameraModel, spec: FoveaSpec, chunk: int = 4096):
    """(N, m, 3) float32: fovea pixel (u, v) of each keypoint and its depth dz (m) relative to the keypoints'
    centroid, through the calibrated camera (see :mod:`armpose_ros.fovea`)."""
    out = np.empty((len(q), len(P_initial), 3), np.float32)
    T = camera.T_camera_base
    c = spec.centre
    for i in range(0, len(q), chunk):
        P = model.pose_points(q[i:i + chunk], P_initial, labels)  # (b, m, 3) base
        X = P @ T[:3, :3].T + T[:3, 3]
        Xf = np.einsum("bji,bmj->bmi", R[i:i + chunk].astype(np.float64), X)  # R^T X
        f = spec.focal(z0[i:i + chunk, None].astype(np.float64))
        out[i:i + chunk, :, 0] = f * Xf[..., 0] / Xf[..., 2] + c
        out[i:i + chunk, :, 1] = f * Xf[..., 1] / Xf[..., 2] + c
        # depth relative to the keypoints' own centroid: the network reads the wrist's shape, not the anchor's
        # depth error (which the image shows only as a few % of scale); the run time adds the first stage's depth
        out[i:i + chunk, :, 2] = Xf[..., 2] - Xf[..., 2].mean(axis=1, keepdims=True)
    return out


def lift_torch(uvdz: torch.Tensor, R: torch.Tensor, z0: torch.Tensor, spec: FoveaSpec) -> torch.Tensor:
    """(B, m, 3) fovea pixels + dz -> camera-frame points (B, m, 3): :meth:`FoveaView.lift`, batched."""
    c, f = spec.centre, spec.focal(z0[:, None])
    z = z0[:, None] + uvdz[..., 2]
    Xf = torch.stack(((uvdz[..., 0] - c) / f * z, (uvdz[..., 1] - c) / f * z, z), -1)
    return Xf @ R.transpose(1, 2)


@torch.no_grad()
def validate(net, imgs, tgt, R, z0, spec, batch: int = 256, precision: str | None = None) -> dict:
    net.eval()
    e3, epx, edz, n = 0.0, 0.0, 0.0, 0
    for i in range(0, len(imgs), batch):
        with autocast(precision):
            p = net(normalize(to_input(imgs[i:i + batch]))).float()
        t = tgt[i:i + batch]
        Xp = lift_torch(p, R[i:i + batch], z0[i:i + batch], spec)
        Xt = lift_torch(t, R[i:i + batch], z0[i:i + batch], spec)
        e3 += (Xp - Xt).norm(dim=-1).mean(1).sum().item()
        epx += (p[..., :2] - t[..., :2]).norm(dim=-1).mean(1).sum().item()
        edz += (p[..., 2] - t[..., 2]).abs().mean(1).sum().item()
        n += len(p)
    return {"val_error_mm": e3 / n * 1000, "val_pixel_px": epx / n, "val_depth_mm": edz / n * 1000}


def train(images, targets, R, z0, spec: FoveaSpec, net_cfg: NetConfig, cfg: TrainConfig, out_dir: Path,
          resume: bool = False, log=print, init: Path | None = None):
    """Train into ``out_dir``; ``resume`` continues its ``last.pt``, ``init`` (a checkpoint of the same network)
    starts from those weights with a fresh optimizer and schedule (ignored when resuming)."""
    from tqdm import tqdm

    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    out_dir.mkdir(parents=True, exist_ok=True)
    val_idx, train_idx, rng = split_indices(len(images), cfg)
    n_val = len(val_idx)
    imgs, tgt = torch.from_numpy(images), torch.from_numpy(targets)
    Rt, zt = torch.from_numpy(R.astype(np.float32)), torch.from_numpy(z0.astype(np.float32))
    net = FoveaNet(net_cfg).to(memory_format=torch.channels_last)
    warm_start(net, init, log)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    run = Run.start(net, opt, cfg, out_dir, len(train_idx), resume, log)
    steps_per_epoch, best = run.steps_per_epoch, run.best
    log(f"{count_parameters(net) / 1e6:.2f} M parameters; {len(train_idx)} train / {n_val} val fovea images; "
        f"{net_cfg.n_points} keypoints; {steps_per_epoch} steps per epoch")
    g, done = run.g, False
    step_fn = compiled(net.forward_with_logits, cfg.compile, log)
    for epoch in range(run.start_epoch, run.max_epochs):
        net.train()
        order = torch.from_numpy(rng.permutation(train_idx))
        t0, running = time.time(), 0.0
        bar = tqdm(range(steps_per_epoch), desc=f"epoch {epoch + 1}", leave=False, mininterval=5)
        for step in bar:
            b = order[step * cfg.batch:(step + 1) * cfg.batch]
            x = to_input(imgs[b])
            if cfg.augment:
                x = augment(x, g)
            y = tgt[b]
            with autocast(cfg.precision):
                pred, logits = step_fn(normalize(x))
            ce = net.heatmap_loss(logits, y[..., :2])
            ld = F.smooth_l1_loss(pred[..., 2] * 100, y[..., 2] * 100, beta=0.5)  # cm
            loss = ce + DEPTH_WEIGHT * ld
            opt.zero_grad(set_to_none=True)
            loss.backward()
            frac = run.fraction()
            run.sched.apply(opt, frac)
            opt.step()
            run.step_count += 1
            running += loss.item()
            if frac >= 1.0:
                done = True
                break
            if step % 20 == 0:
                bar.set_postfix(loss=f"{running / (step + 1):.3f}")
        dt = time.time() - t0
        n_steps = step + 1
        val = validate(net, imgs[val_idx], tgt[val_idx], Rt[val_idx], zt[val_idx], spec, precision=cfg.precision)
        row = {"epoch": epoch + 1, "train_loss": running / n_steps, **val, "lr": opt.param_groups[0]["lr"],
               "epoch_s": dt, "img_per_s": n_steps * cfg.batch / dt, "elapsed_min": (time.time() - run.t_start) / 60}
        write_csv_row(run.csv_path, row, fresh=run.fresh_csv(epoch))
        log(f"epoch {epoch + 1}: loss {row['train_loss']:.3f}, val {val['val_error_mm']:.1f} mm "
            f"({val['val_pixel_px']:.2f} px, depth {val['val_depth_mm']:.1f} mm), {row['img_per_s']:.0f} img/s")
        improved = val["val_error_mm"] < best
        best = min(best, val["val_error_mm"])
        save_checkpoints(out_dir, net, opt, epoch, best, improved, time.time() - run.t_start,
                         {"cfg": net_cfg.to_dict(), "fovea": spec.to_dict()})
        plot_fovea_curves(run.csv_path, out_dir / "curves.png")
        if done:
            log(f"schedule finished after epoch {epoch + 1} ({(time.time() - run.t_start) / 60:.1f} min)")
            break
    state = torch.load(out_dir / "best.pt", weights_only=False)
    net.load_state_dict(state["net"])
    return net.eval()


def plot_fovea_curves(csv_path: Path, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(csv.DictReader(csv_path.open()))
    if not rows:
        return
    ep = [int(r["epoch"]) for r in rows]
    fig, ax = plt.subplots(figsize=(6, 3.5))
    ax.plot(ep, [float(r["train_loss"]) for r in rows], label="train loss (CE + depth)")
    ax.plot(ep, [float(r["val_error_mm"]) for r in rows], label="validation 3-D error (mm)")
    ax.plot(ep, [float(r["val_pixel_px"]) for r in rows], label="validation pixel error (fovea px)")
    ax.set_xlabel("epoch")
    ax.set_yscale("log")
    ax.grid(True, alpha=0.3)
    ax.legend()
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)


def prepare_data(data: Path, keypoints: Path | None = None):
    """Images, targets and the fovea geometry of a fovea dataset, in memory."""
    from offline.sim.dataset import SyntheticDataset

    images, q, info = load_training_arrays(data)
    if not info.get("config", {}).get("fovea", {}).get("enabled"):
        raise ValueError(f"{data} is not a fovea dataset (datagen with --set fovea.enabled=true)")
    spec, model, sel, P_initial, labels = fovea_points(info, keypoints)
    lab = SyntheticDataset(data).labels()
    camera = CameraModel.from_dict(info["camera"], source=f"{data} manifest camera")
    tgt = fovea_targets(model, P_initial, labels, q, lab["fovea_R"], lab["fovea_z0"], camera, spec)
    return images, tgt, lab["fovea_R"], lab["fovea_z0"], spec, sel


def main(argv=None):
    reexec_with_malloc_env("offline.learn.train_fovea", argv)
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", required=True, type=Path, help="fovea dataset folder written by offline.sim.datagen")
    p.add_argument("--out", required=True, type=Path, help="run folder: checkpoints, log.csv, curves.png")
    p.add_argument("--keypoints", type=Path, help="keypoint selection JSON (default: models/keypoints_<tool>.json)")
    p.add_argument("--epochs", type=int, default=20)
    p.add_argument("--batch", type=int, default=64)
    p.add_argument("--lr", type=float, default=2e-3)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--time-budget-min", type=float, default=0.0)
    p.add_argument("--resume", action="store_true")
    p.add_argument("--init", type=Path, help="start from this checkpoint's weights (best.pt or <name>_fovea.pt) "
                   "with a fresh schedule")
    p.add_argument("--stride", type=int, default=8, choices=(4, 8), help="feature stride of the coordinate head")
    p.add_argument("--no-compile", action="store_true", help="train eager, without torch.compile")
    a = p.parse_args(argv)
    t = time.time()
    images, tgt, R, z0, spec, sel = prepare_data(a.data, a.keypoints)
    net_cfg = fovea_net_config(spec, len(sel), a.stride)
    cfg = TrainConfig(epochs=a.epochs, batch=a.batch, lr=a.lr, seed=a.seed, threads=a.threads,
                      time_budget_min=a.time_budget_min, compile=not a.no_compile)
    train(images, tgt, R, z0, spec, net_cfg, cfg, a.out, resume=a.resume, init=a.init)
    (a.out / "train_info.json").write_text(json.dumps({"train_seconds": time.time() - t, "config": cfg.__dict__,
                                                       "net": net_cfg.to_dict(), "fovea": spec.to_dict(),
                                                       "keypoint_index": sel.tolist(), "data": str(a.data)},
                                                      indent=1))


if __name__ == "__main__":
    main()
