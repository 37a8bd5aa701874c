"""A campaign run: train the perspective generator on fresh renders, without a fixed data set.

    python -m offline.learn.stream --out runs/c2 --hours 2.5          # from models/campaign/kr6r900sixx.pt
    python -m offline.learn.stream --out runs/c2 --hours 2.5 --resume # continue runs/c2/last.pt after a stop
    torchrun --nproc-per-node 2 -m offline.learn.stream --out runs/c2 --device cuda   # DDP: NCCL, or gloo on CPU

More passes over the same images stopped paying (a first stage trained 75 more minutes on its 150 000 images
moved 81.4 -> 80.1 mm), so the data grows with the training: a renderer process (``offline.sim.datagen``, one
chunk of ``--chunk`` images after another, each with a seed of its own that no run reuses: the checkpoint carries
the next one) feeds a pool; batches are drawn from the pool and a chunk leaves it once its images have been
trained on ``--max-uses`` times on average.  When the pool runs dry the trainer waits for the renderer, so an image
is never used more than that; while the pool is full the renderer waits (``--ahead`` chunks rendered), so the
CPU goes where it is short.  ``log.csv`` gets one row per validation
(``--eval-minutes``) with both rates (images rendered and trained per hour), the images seen and the distinct ones.

The learning rate warms up and decays over the run's ``--hours`` (a warm restart per run); ``last.pt`` (weights,
optimizer, counters, the next seed) is written at each validation, so ``--resume`` continues a stopped run.
At the end ``<name>.pt`` (weights, network config, the campaign's counters) is what ``models/campaign/`` keeps,
and ``--export DIR`` writes the ONNX model with the shipped model's metadata and the campaign's fovea.
"""
from __future__ import annotations

import argparse
import copy
import json
import os
import queue
import shutil
import subprocess
import sys
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

from armpose_ros.paths import SOURCE_ROOT
from offline.learn.network import FoveaNet, NetConfig, build_network, count_parameters
from offline.learn.train import (
    Schedule,
    augment,
    autocast,
    compute_targets,
    default_precision,
    evaluate,
    image_targets,
    lift_geometry,
    load_labels,
    load_training_arrays,
    normalize,
    plot_curves,
    point_loss,
    setup_targets,
    to_input,
    write_csv_row,
)

CAMPAIGN = SOURCE_ROOT / "models" / "campaign"
FIRST_SEED = 20_000  # chunk seeds start here when the checkpoint names none (runs c1 and before used 0-101)
FOVEA_FIRST_SEED = 30_000_000  # the fovea stage's chunk seeds: a range of their own


@dataclass
class StreamConfig:
    hours: float = 2.5
    chunk: int = 4000  # images per rendered chunk (about 40 s of one core)
    max_uses: float = 4.0  # a chunk leaves the pool once its images have been trained on this many times on average
    pool_chunks: int = 6  # most chunks held at once (4000 images of 128x128 are 200 MB)
    ahead: int = 2  # chunks rendered ahead of the pool
    shadow_prob: float = 0.3  # share of renders with cast shadows (every real cell has them)
    val_count: int = 2000
    val_seed: int = 8_000_003  # the run's own validation renders (not the campaign's held-out 7000001)
    eval_minutes: float = 10.0
    batch: int = 64
    lr: float = 2e-3
    weight_decay: float = 1e-4
    heatmap_weight: float = 0.1
    threads: int = 2
    render_nice: int = 5
    precision: str = ""
    device: str = "cpu"
    val_dir: str = ""  # where the validation renders are kept (default: data/stream_val/seed_<val_seed>_<count>)
    max_steps: int = 0  # > 0: stop after this many steps (tests)
    seed: int = 0
    stage: str = "first"  # "first": the perspective generator; "fovea": the wrist fovea's network
    fovea_size: int = 0  # the fovea's pixels a side (0: the start's, else the shipped 96)
    fovea_half_width_m: float = 0.0  # its half width at the anchor (0: the start's, else the shipped 0.32 m)


def fovea_spec(cfg: StreamConfig, start: dict | None = None):
    """The fovea a fovea-stage run trains for: ``--fovea-size`` / ``--fovea-half-width-m`` over the start's."""
    from armpose_ros.fovea import FoveaSpec

    base = FoveaSpec.from_dict(start["fovea"]) if start and start.get("fovea") else FoveaSpec()
    return FoveaSpec(cfg.fovea_size or base.size, cfg.fovea_half_width_m or base.half_width_m, base.links)


def datagen_overrides(cfg: StreamConfig, spec=None) -> dict:
    """The renders a stage trains on: the shipped data's (supersampled 2x) with cast shadows; for the fovea
    (``spec``), the fovea's view itself at its size, with the shipped fovea data's occluders."""
    over = {"render": {"tool": "gripper", "supersample": 2}}
    if cfg.stage == "fovea":
        over["render"].update({"width": spec.size, "height": spec.size})
        over["fovea"] = {"enabled": True, "size": spec.size, "half_width_m": spec.half_width_m}
        over["distractors"] = {"occluder_prob": 0.3}
    if cfg.shadow_prob > 0:
        over["lights"] = {"shadow_prob": cfg.shadow_prob, "shadow_size": 256}
    return over


def render_command(out: Path, count: int, seed: int, overrides: dict) -> list[str]:
    sets = [f"{sec}.{k}={json.dumps(v)}" for sec, d in overrides.items() for k, v in d.items()]
    return [sys.executable, "-m", "offline.sim.datagen", "--out", str(out), "--count", str(count), "--seed",
            str(seed), "--no-progress", "--overwrite", *[a for s in sets for a in ("--set", s)]]


def render(out: Path, count: int, seed: int, overrides: dict, nice: int = 0) -> Path:
    """Render one chunk in its own process (EGL and torch stay apart); the folder once it is complete."""
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "LP_NUM_THREADS": "0",
           "OMP_NUM_THREADS": "1"}
    r = subprocess.run(render_command(out, count, seed, overrides), env=env, capture_output=True, text=True,
                       preexec_fn=(lambda: os.nice(nice)) if nice else None, cwd=SOURCE_ROOT)
    if r.returncode != 0:
        raise RuntimeError(f"rendering chunk seed {seed} failed:\n{r.stderr[-2000:]}")
    return out


class Renderer:
    """Chunks of fresh renders, one after another in a background thread, ``ahead`` of the trainer."""

    def __init__(self, root: Path, cfg: StreamConfig, first_seed: int, overrides: dict | None = None):
        self.root, self.cfg, self.next_seed = root, cfg, first_seed
        self.overrides = overrides or datagen_overrides(cfg)
        self.ready: queue.Queue = queue.Queue(maxsize=max(1, cfg.ahead))
        self.rendered, self.error, self._stop = 0, None, threading.Event()
        self.thread = threading.Thread(target=self._loop, daemon=True)
        self.thread.start()

    def _loop(self):
        over = self.overrides
        while not self._stop.is_set():
            seed, self.next_seed = self.next_seed, self.next_seed + 1
            try:
                path = render(self.root / f"chunk_{seed}", self.cfg.chunk, seed, over, self.cfg.render_nice)
            except Exception as e:  # noqa: BLE001 - reported by get()
                self.error = e
                return
            self.rendered += self.cfg.chunk
            while not self._stop.is_set():
                try:
                    self.ready.put((seed, path), timeout=1.0)
                    break
                except queue.Full:
                    continue

    def get(self, block: bool):
        if self.error is not None:
            raise self.error
        try:
            return self.ready.get(block=block, timeout=600 if block else None)
        except queue.Empty:
            if block:
                raise RuntimeError("no chunk rendered in 10 minutes") from None
            return None

    def stop(self):
        self._stop.set()


@dataclass
class Chunk:
    seed: int
    images: torch.Tensor  # (n, H, W, 3) uint8
    targets: torch.Tensor  # (n, views, points, 3) float32, metres
    uv: torch.Tensor  # (n, points, 2) pixels
    uses: float = 0.0  # images trained / images


class Pool:
    """The chunks being trained on; a batch is drawn uniformly over their images."""

    def __init__(self, cfg: StreamConfig, rank_seed: int):
        self.cfg, self.chunks = cfg, []
        self.g = np.random.default_rng(rank_seed)

    def add(self, c: Chunk):
        self.chunks.append(c)

    def evict(self, n: int, world: int = 1) -> list[int]:
        """Drop the chunks the next batch of ``n`` a rank would take past ``max_uses`` (and the oldest beyond
        ``pool_chunks``); their seeds."""
        keep = list(self.chunks)
        while len(keep) > self.cfg.pool_chunks:
            keep.pop(0)
        while keep:
            share = n * world / sum(len(c.images) for c in keep)
            left = [c for c in keep if c.uses + share <= self.cfg.max_uses + 1e-9]
            if len(left) == len(keep):
                break
            keep = left
        gone = [c.seed for c in self.chunks if c not in keep]
        self.chunks = keep
        return gone

    @property
    def size(self) -> int:
        return sum(len(c.images) for c in self.chunks)

    def batch(self, n: int, world: int = 1):
        sizes = np.array([len(c.images) for c in self.chunks])
        pick = self.g.integers(0, sizes.sum(), n)
        which = np.searchsorted(np.cumsum(sizes), pick, side="right")
        local = pick - np.concatenate([[0], np.cumsum(sizes)[:-1]])[which]
        xs, ys, uvs = [], [], []
        for k, c in enumerate(self.chunks):
            idx = torch.from_numpy(local[which == k])
            if len(idx):
                xs.append(c.images[idx])
                ys.append(c.targets[idx])
                uvs.append(c.uv[idx])
        for c in self.chunks:  # the expected uses, the same on every rank (each draws its own batch)
            c.uses += n * world / sizes.sum()
        return torch.cat(xs), torch.cat(ys), torch.cat(uvs)


class _Kinematics:
    """What turns a rendered folder into training arrays: the dataset's keypoints, viewpoints and targets."""

    def __init__(self, info: dict):
        self.net_cfg, self.model, self.T_V, self.P_initial, self.labels = setup_targets(info, None)

    def load(self, seed: int, folder: Path) -> Chunk:
        images, q, _info = load_training_arrays(folder)
        tgt = compute_targets(self.model, self.T_V, self.P_initial, self.labels, q)
        lab = load_labels(folder)
        uv = image_targets(tgt, self.T_V, lab["K"], lab["T_base_camera"])
        return Chunk(seed, torch.from_numpy(images), torch.from_numpy(tgt), torch.from_numpy(uv))


class _FoveaKinematics:
    """The fovea stage's: its keypoints (those on the fovea's links) and targets (fovea pixel and depth offset)."""

    def __init__(self, info: dict):
        from armpose_ros.camera import CameraModel
        from offline.learn.train_fovea import fovea_net_config, fovea_points

        self.spec, self.model, self.sel, self.P_initial, self.labels = fovea_points(info, None)
        self.camera = CameraModel.from_dict(info["camera"], source="the stream's validation manifest")
        self.net_cfg = fovea_net_config(self.spec, len(self.sel))

    def arrays(self, folder: Path):
        from offline.learn.train_fovea import fovea_targets
        from offline.sim.dataset import SyntheticDataset

        images, q, _info = load_training_arrays(folder)
        lab = SyntheticDataset(folder).labels()
        tgt = fovea_targets(self.model, self.P_initial, self.labels, q, lab["fovea_R"], lab["fovea_z0"],
                            self.camera, self.spec)
        return images, tgt, lab["fovea_R"].astype(np.float32), lab["fovea_z0"].astype(np.float32)

    def load(self, seed: int, folder: Path) -> Chunk:
        images, tgt, _R, _z0 = self.arrays(folder)
        t = torch.from_numpy(tgt)
        return Chunk(seed, torch.from_numpy(images), t, t[..., :2].contiguous())


def _load_matching(net, state: dict, log) -> None:
    """The start's weights where their shapes fit ``net``; a fovea of another size keeps its encoder and
    pyramid and starts its coordinate head afresh (the head's shapes follow the input size)."""
    own = net.state_dict()
    fit = {k: v for k, v in state.items() if k in own and tuple(v.shape) == tuple(own[k].shape)}
    fresh = sorted({k.rsplit(".", 1)[0] for k in own if k not in fit})
    net.load_state_dict(fit, strict=False)
    if fresh:
        log(f"new (shapes changed): {', '.join(fresh)}")


class _WithLogits(torch.nn.Module):
    """The network's training forward (clouds and head logits) as ``forward``, so that DDP hooks it."""

    def __init__(self, net):
        super().__init__()
        self.net = net

    def forward(self, x):
        return self.net.forward_with_logits(x)


@dataclass
class Counters:
    """What the campaign adds up across runs, carried in the checkpoint."""

    next_seed: int = FIRST_SEED
    images_seen: int = 0
    distinct_images: int = 0
    train_seconds: float = 0.0


@torch.no_grad()
def validate(net, images: torch.Tensor, targets: torch.Tensor, device: torch.device, precision: str,
             batch: int = 256) -> float:
    """Mean point distance (m) over the validation set, on the training's device."""
    if device.type == "cpu":
        return evaluate(net, images, targets, batch, precision)
    net.eval()
    err = 0.0
    for i in range(0, len(images), batch):
        with torch.autocast("cuda", dtype=torch.bfloat16):
            p = net(normalize(to_input(images[i:i + batch])).to(device)).float()
        err += (p - targets[i:i + batch].to(device)).norm(dim=-1).mean((1, 2)).sum().item()
    return err / len(images)


def _dist():
    import torch.distributed as dist

    return dist if dist.is_available() and dist.is_initialized() else None


def ranks_agree(net) -> None:
    """Raise unless every rank holds the same weights and buffers (DDP keeps them so; a divergence is a bug)."""
    dist = _dist()
    flat = torch.cat([v.detach().double().flatten().cpu() for v in net.state_dict().values()])
    mine = torch.tensor([flat.sum().item(), (flat * torch.arange(len(flat), dtype=torch.float64)).sum().item()])
    everyone = [torch.zeros_like(mine) for _ in range(dist.get_world_size())]
    dist.all_gather(everyone, mine)
    if any(not torch.equal(e, everyone[0]) for e in everyone):
        raise RuntimeError(f"the ranks' weights differ after training: checksums {[e.tolist() for e in everyone]}")
    if dist.get_rank() == 0:
        print(f"all {len(everyone)} ranks hold the same weights (checksum {everyone[0][0].item():.6f})")


def init_distributed(device: str):
    """torchrun's environment -> a process group (NCCL on CUDA, gloo on CPU); (rank, world size)."""
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1:
        return 0, 1
    import torch.distributed as dist

    dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
    return dist.get_rank(), dist.get_world_size()


def load_start(out: Path, init: Path | None, resume: bool, stage: str = "first"):
    """(state to load, is it a resume of this run's last.pt): this run's ``last.pt`` with ``--resume``, else the
    campaign's checkpoint (``--init``), else None (a network from scratch)."""
    last = out / "last.pt"
    if resume and last.is_file():
        return torch.load(last, weights_only=False), True
    if init is not None and Path(init).suffix == ".onnx" and Path(init).is_file():
        return onnx_start(Path(init), stage=stage), False
    if init is not None and Path(init).is_file():
        return torch.load(init, weights_only=False), False
    if init is not None:
        raise FileNotFoundError(f"{init} not found: the campaign's checkpoint, or pass --init none to start afresh")
    return None, False


def onnx_start(model: Path, campaign: Path = CAMPAIGN / "kr6r900sixx.pt", stage: str = "first") -> dict:
    """A start from an exported model (the shipped one: no checkpoint of it was kept): its network config from
    its metadata, its weights loaded once the network is built (``"onnx"``), and the campaign's counters, so the
    run renders from the campaign's next seed on (no run trains on another's renders).  ``stage`` "fovea": the
    model's wrist fovea (``model`` is the main ONNX file or its ``_fovea.onnx``), with its spec and keypoints."""
    from armpose_ros.metadata import ModelMetadata

    main = model.with_name(model.name.replace("_fovea.onnx", ".onnx"))
    md = ModelMetadata.load(main.with_suffix(".json"))
    training = (md.extra or {}).get("training", {})
    if stage == "fovea" and campaign == CAMPAIGN / "kr6r900sixx.pt":
        campaign = CAMPAIGN / "kr6r900sixx_fovea.pt"  # the fovea's seeds are a range of their own
    c = torch.load(campaign, weights_only=False).get("counters", {}) if campaign.is_file() else {}
    if stage == "fovea":
        net = (training.get("fovea") or {}).get("net")
        if md.fovea is None or not net:
            raise ValueError(f"{main.with_suffix('.json')} names no fovea with its network (extra.training.fovea.net)")
        return {"cfg": net, "onnx": str(main.with_name(md.fovea.file)), "fovea": md.fovea.spec.to_dict(),
                "keypoint_index": list(md.fovea.keypoint_index),
                "counters": {**asdict(Counters()), "next_seed": c.get("next_seed", FOVEA_FIRST_SEED)}}
    net = training.get("net")
    if not net:
        raise ValueError(f"{main.with_suffix('.json')} says nothing of the network it holds (extra.training.net)")
    return {"cfg": net, "onnx": str(model), "counters": {**asdict(Counters()), "next_seed": c.get("next_seed", 0)}}


def train_stream(out: Path, cfg: StreamConfig, init: Path | None = CAMPAIGN / "kr6r900sixx.pt",
                 resume: bool = False, log=print, rank: int = 0, world: int = 1):
    """Train into ``out`` (rank ``rank`` of ``world`` DDP processes; rank 0 renders, every rank loads)."""
    torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    out.mkdir(parents=True, exist_ok=True)
    device = torch.device(cfg.device)
    precision = cfg.precision or (default_precision() if device.type == "cpu" else "bf16")
    fovea = cfg.stage == "fovea"
    if cfg.stage not in ("first", "fovea"):
        raise ValueError(f"--stage {cfg.stage!r}: 'first' or 'fovea'")
    state, resuming = load_start(out, init, resume, cfg.stage)
    spec = fovea_spec(cfg, state) if fovea else None
    name = f"seed_{cfg.val_seed}_{cfg.val_count}" + (f"_fovea{spec.size}_{spec.half_width_m:g}" if fovea else "")
    vdir = Path(cfg.val_dir or SOURCE_ROOT / "data" / "stream_val" / name)
    if rank == 0 and not (vdir / "manifest.json").is_file():
        log(f"rendering the run's validation set ({cfg.val_count} images, seed {cfg.val_seed})")
        render(vdir, cfg.val_count, cfg.val_seed, datagen_overrides(cfg, spec))
    if world > 1:
        _dist().barrier()
    vimg, vq, info = load_training_arrays(vdir)
    if fovea:
        from offline.learn.train_fovea import DEPTH_WEIGHT
        from offline.learn.train_fovea import validate as validate_fovea

        kin = _FoveaKinematics(info)
        _, vtgt, vR, vz0 = kin.arrays(vdir)
        vR_t, vz0_t = torch.from_numpy(vR), torch.from_numpy(vz0)
    else:
        kin = _Kinematics(info)
        vtgt = compute_targets(kin.model, kin.T_V, kin.P_initial, kin.labels, vq)
    vimg_t, vtgt_t = torch.from_numpy(vimg), torch.from_numpy(vtgt)
    net_cfg = NetConfig.from_dict(state["cfg"]) if state else kin.net_cfg
    if fovea and net_cfg.input_size != spec.size:
        net_cfg = NetConfig.from_dict({**net_cfg.to_dict(), "input_size": spec.size})
    if net_cfg.twin_head:
        raise ValueError("the streamed training has no twin labels yet: train the twin head with offline.learn.train")
    if fovea:
        net = FoveaNet(net_cfg)
    else:
        net = build_network(net_cfg, lift_geometry(info, kin.T_V, vtgt))
    if state and "onnx" in state:
        from offline.learn.warmstart import net_from_onnx, restore_batch_statistics

        start_cfg = NetConfig.from_dict(state["cfg"])
        src = net_from_onnx(Path(state["onnx"]), start_cfg, template=None if fovea else net.state_dict(),
                            build=FoveaNet if fovea else build_network)
        _load_matching(net, src.state_dict(), log)
        restore_batch_statistics(net, normalize(to_input(vimg_t[:256])))
        log(f"network from {state['onnx']} (folded BatchNorms restored on 256 validation renders)")
    elif state and fovea:
        _load_matching(net, state["net"], log)
    elif state:
        net.load_state_dict(state["net"])
    net = net.to(device, memory_format=torch.channels_last)
    opt = torch.optim.AdamW(net.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    counters = Counters(**state["counters"]) if state and "counters" in state else \
        Counters(next_seed=FOVEA_FIRST_SEED if fovea else FIRST_SEED)
    elapsed0, best, row_no = 0.0, float("inf"), 0
    if resuming:
        opt.load_state_dict(state["opt"])
        elapsed0, best, row_no = state["elapsed_s"], state["best"], state["row"]
        log(f"resumed {out / 'last.pt'} at {elapsed0 / 60:.1f} min")
    elif state:
        log(f"weights from {init}; chunk seeds from {counters.next_seed}")
    step_net = _WithLogits(net)
    if world > 1:
        from torch.nn.parallel import DistributedDataParallel

        step_net = DistributedDataParallel(step_net)
    sched = Schedule(cfg.lr)
    budget_s = cfg.hours * 3600.0
    pool = Pool(cfg, cfg.seed * 1000 + rank + 7919 * row_no)
    g = torch.Generator().manual_seed(cfg.seed + 31 * rank + row_no)
    renderer = Renderer(out / "stream", cfg, counters.next_seed, datagen_overrides(cfg, spec)) if rank == 0 else None
    log(f"{count_parameters(net) / 1e6:.2f} M parameters, {precision}, {world} process(es) on {device}; "
        f"chunks of {cfg.chunk}, at most {cfg.max_uses:g} uses an image, {cfg.hours:g} h")
    csv_path = out / "log.csv"
    t_start = time.time() - elapsed0
    t_row, trained_row, loss_row, steps_row, train_s_row = time.time(), 0, 0.0, 0, 0.0
    rendered_at_row, step = (renderer.rendered if renderer else 0), 0
    seeds_used = []
    # what export_fovea needs of a fovea checkpoint: its spec and keypoints (indices into the model's)
    fovea_extra = {"fovea": spec.to_dict(), "keypoint_index": [int(i) for i in kin.sel]} if fovea else {}

    def next_chunk(block: bool):
        """rank 0 decides: (seed, folder) or None; every rank loads the same folder."""
        item = renderer.get(block) if rank == 0 else None
        if world > 1:
            box = [item]
            _dist().broadcast_object_list(box, src=0)
            item = box[0]
        return None if item is None else kin.load(*item)

    while True:
        frac = (time.time() - t_start) / budget_s
        if world > 1:
            f = torch.tensor([frac], dtype=torch.float64)
            _dist().broadcast(f, src=0)
            frac = float(f)
        done = frac >= 1.0 or (cfg.max_steps and step >= cfg.max_steps)
        due = time.time() - t_row >= cfg.eval_minutes * 60 or done
        if due and steps_row and rank == 0:
            if fovea:
                vnet = net if device.type == "cpu" else copy.deepcopy(net).cpu()  # its validation is on the CPU
                val_mm = validate_fovea(vnet, vimg_t, vtgt_t, vR_t, vz0_t, spec,
                                        precision=precision if device.type == "cpu" else None)["val_error_mm"]
            else:
                val_mm = validate(net, vimg_t, vtgt_t, device, precision) * 1000
            row_no += 1
            now = time.time()
            hours_row = (now - t_row) / 3600
            rendered = (renderer.rendered if renderer else 0) - rendered_at_row
            row = {"epoch": row_no, "train_loss_mm": loss_row / steps_row * 1000, "val_error_mm": val_mm,
                   "lr": opt.param_groups[0]["lr"], "epoch_s": train_s_row,
                   "img_per_s": trained_row / max(train_s_row, 1e-9), "elapsed_min": (now - t_start) / 60,
                   "images_seen": counters.images_seen, "distinct_images": counters.distinct_images,
                   "rendered_per_h": rendered / hours_row, "trained_per_h": trained_row / hours_row,
                   "pool_images": pool.size, "mean_uses": counters.images_seen / max(counters.distinct_images, 1)}
            t_row, trained_row, loss_row, steps_row, train_s_row = now, 0, 0.0, 0, 0.0
            rendered_at_row = renderer.rendered if renderer else 0
            improved = val_mm < best
            best = min(best, val_mm)
            write_csv_row(csv_path, row, fresh=not csv_path.is_file() or (row_no == 1 and not resuming))
            log(f"{row['elapsed_min']:.0f} min: val {val_mm:.1f} mm, train {row['train_loss_mm']:.1f} mm, "
                f"{row['trained_per_h']:.0f} img/h trained, {row['rendered_per_h']:.0f} img/h rendered, "
                f"{counters.images_seen} seen of {counters.distinct_images} distinct")
            counters.next_seed = renderer.next_seed - renderer.ready.qsize() if renderer else counters.next_seed
            extra = {"cfg": net_cfg.to_dict(), "counters": asdict(counters), "stream": asdict(cfg), **fovea_extra}
            if improved:
                torch.save({"net": net.state_dict(), **extra}, out / "best.pt")
            torch.save({"net": net.state_dict(), "opt": opt.state_dict(), "elapsed_s": now - t_start,
                        "best": best, "row": row_no, **extra}, out / "last.pt")
            plot_curves(csv_path, out / "curves.png")
        if done:
            break
        # a new chunk only into a free place: else the renderer, its queue full, waits and the cores train
        new = next_chunk(block=False) if len(pool.chunks) < cfg.pool_chunks else None
        if new is not None:
            pool.add(new)
            counters.distinct_images += len(new.images)
            seeds_used.append(new.seed)
        for seed in pool.evict(cfg.batch, world):  # used up: its renders go (data is never kept)
            if renderer is not None:
                shutil.rmtree(renderer.root / f"chunk_{seed}", ignore_errors=True)
        while not pool.chunks:
            new = next_chunk(block=True)
            pool.add(new)
            counters.distinct_images += len(new.images)
            seeds_used.append(new.seed)
        t0 = time.time()
        x_u8, y, uv = pool.batch(cfg.batch, world)
        x = augment(to_input(x_u8), g)
        net.train()
        w_hm = cfg.heatmap_weight * max(0.0, 1.0 - frac)
        with autocast(precision) if device.type == "cpu" else torch.autocast("cuda", dtype=torch.bfloat16):
            pred, logits = step_net(normalize(x).to(device, memory_format=torch.channels_last))
        y, uv = y.to(device), uv.to(device)
        if fovea:  # as offline.learn.train_fovea: the pixels' cross-entropies and the depth offset's smooth L1 (cm)
            loss = net.heatmap_loss(tuple(t.float() for t in logits), uv) + DEPTH_WEIGHT * F.smooth_l1_loss(
                pred[..., 2].float() * 100, y[..., 2] * 100, beta=0.5)
        else:
            loss = point_loss(pred.float(), y)
        if w_hm > 0 and not fovea:
            loss = loss + w_hm * net.heatmap_loss(tuple(t.float() for t in logits), uv)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        sched.apply(opt, frac)
        opt.step()
        step += 1
        counters.images_seen += cfg.batch * world
        counters.train_seconds += time.time() - t0
        trained_row += cfg.batch * world
        train_s_row += time.time() - t0
        steps_row += 1
        loss_row += F.smooth_l1_loss(pred.detach().float(), y, beta=0.01).item()
    if world > 1:  # DDP syncs the buffers (batch-norm statistics) at each forward, from rank 0: once more
        for b in net.buffers():
            _dist().broadcast(b, src=0)
        ranks_agree(net)
    if renderer:
        renderer.stop()
        counters.next_seed = renderer.next_seed  # a chunk rendered ahead and unused is skipped, never reused
    if rank == 0:
        final = out / ("kr6r900sixx_fovea.pt" if fovea else "kr6r900sixx.pt")
        torch.save({"net": net.state_dict(), "cfg": net_cfg.to_dict(), "counters": asdict(counters),
                    "seeds": [min(seeds_used, default=0), max(seeds_used, default=0)],
                    "datagen": datagen_overrides(cfg, spec), **fovea_extra}, final)
        log(f"done: {counters.images_seen} images trained on, {counters.distinct_images} distinct, best val "
            f"{best:.1f} mm; {final}")
    return net.eval()


def export(out: Path, model_dir: Path, fovea_ckpt: Path | str = CAMPAIGN / "kr6r900sixx_fovea.pt") -> Path:
    """The run's network as ONNX with the shipped model's metadata (camera, keypoints, viewpoints: the same) and
    the campaign's fovea (``fovea_ckpt``; ``"shipped"``: the shipped model's fovea ONNX, copied as it is);
    ``extra.training`` says what it trained on (for ``offline.learn.campaign``)."""
    from armpose_ros.fovea import FoveaSpec
    from armpose_ros.metadata import ModelMetadata
    from offline.learn.export import export_fovea, export_onnx
    from offline.learn.network import FoveaNet

    state = torch.load(out / "kr6r900sixx.pt", weights_only=False)
    net = build_network(NetConfig.from_dict(state["cfg"]))
    net.load_state_dict(state["net"])
    md = ModelMetadata.load(SOURCE_ROOT / "models" / "kr6r900sixx.json")
    shipped_fovea = md.fovea
    md.fovea = None
    if hasattr(md, "calibration"):
        md.calibration = None  # the shipped model's; offline.evaluation.calibrate measures this one's
    c = state["counters"]
    md.extra = {"training": {"dataset": None, "images": int(c["distinct_images"]),
                             "seed": f"stream{state['seeds'][0]}-{state['seeds'][1]}",
                             "datagen_config": state["datagen"], "net": state["cfg"],
                             "train_config": {"threads": StreamConfig.threads}, "images_seen": int(c["images_seen"])}}
    if str(fovea_ckpt) == "shipped":
        md.fovea = shipped_fovea
        md.extra["training"]["fovea"] = "shipped"
        path = export_onnx(net, md, model_dir)
        shutil.copyfile(SOURCE_ROOT / "models" / shipped_fovea.file, Path(model_dir) / shipped_fovea.file)
        return path
    path = export_onnx(net, md, model_dir)
    f = torch.load(fovea_ckpt, weights_only=False)
    fc = f.get("counters") or {}
    md.extra["training"]["fovea"] = {  # what a later --stage fovea --init <this .onnx> and the campaign read
        "dataset": None, "net": f["cfg"], "train_config": {"threads": StreamConfig.threads},
        **({"images": int(fc["distinct_images"]), "images_seen": int(fc["images_seen"])} if fc else {}),
        **({"seed": f"stream{f['seeds'][0]}-{f['seeds'][1]}"} if f.get("seeds") else {}),
        **({"datagen_config": f["datagen"]} if f.get("datagen") else {})}
    fnet = FoveaNet(NetConfig.from_dict(f["cfg"]))
    fnet.load_state_dict(f["net"])
    export_fovea(fnet, md, FoveaSpec.from_dict(f["fovea"]), np.asarray(f["keypoint_index"]), model_dir)
    return path


def main(argv=None):
    from offline.learn.train import reexec_with_malloc_env

    reexec_with_malloc_env("offline.learn.stream", argv)
    d = StreamConfig()
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--out", type=Path, required=True, help="run folder: log.csv, last.pt, <name>.pt, stream/")
    p.add_argument("--init", default=None,
                   help="checkpoint to start from (default: the campaign's last of the stage: models/campaign/"
                        "kr6r900sixx.pt, or kr6r900sixx_fovea.pt with --stage fovea), or an exported model (.onnx "
                        "with its .json: its weights, unfolded; the fovea's with --stage fovea); 'none': from scratch")
    p.add_argument("--resume", action="store_true", help="continue this run's last.pt (same schedule)")
    p.add_argument("--export", type=Path, default=None, metavar="DIR",
                   help="only export the run's <name>.pt as ONNX (+ metadata, fovea) into DIR")
    p.add_argument("--fovea", default=str(CAMPAIGN / "kr6r900sixx_fovea.pt"),
                   help="with --export: the fovea checkpoint, or 'shipped' (the shipped model's fovea, as it is)")
    for k, v in asdict(d).items():
        if k in ("precision",):
            continue
        p.add_argument(f"--{k.replace('_', '-')}", type=type(v), default=v)
    p.add_argument("--precision", default="", choices=["", "bf16", "fp32"])
    a = p.parse_args(argv)
    if a.export is not None:
        print(export(a.out, a.export, a.fovea))
        return
    cfg = StreamConfig(**{k: getattr(a, k) for k in asdict(d)})
    rank, world = init_distributed(cfg.device)
    if cfg.device.startswith("cuda") and world > 1:
        cfg.device = f"cuda:{int(os.environ.get('LOCAL_RANK', 0))}"
    default_init = CAMPAIGN / ("kr6r900sixx_fovea.pt" if cfg.stage == "fovea" else "kr6r900sixx.pt")
    init = None if a.init == "none" else Path(a.init) if a.init else default_init
    train_stream(a.out, cfg, init, a.resume, rank=rank, world=world,
                 log=print if rank == 0 else (lambda *_: None))
    if world > 1:
        _dist().destroy_process_group()


if __name__ == "__main__":
    main()
