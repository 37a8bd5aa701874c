"""Evaluate a shipped model as the paper does, always through the runtime path.

Fresh 640x480 images are rendered with the training randomization from seeds never
used in training, then go through exactly what the node runs: ``crop_and_resize``
+ normalization (metadata), onnxruntime, the pose estimator and the optimizer.

- the paper's sweep (section V): each joint iterated over its range in 1 degree steps,
  the others random; per-joint RMSE and the Fig. 9 plots;
- Table II: per-joint RMSE binned by the visibility of the joint's link
  (30, 50, 70 % +- 10 % and above 90 %), with counts, beside the paper's values;
- per-joint MAE, ADD (mean keypoint distance, mm) and ADD-AUC over 0-100 mm;
- the paper's optimizer and the joint refinement side by side;
- time per frame of each stage.

    python -m offline.evaluation.evaluate --model models/kr6r900sixx.onnx --out reports
    python -m offline.evaluation.evaluate --quick ...   # a small variant for CI
"""
from __future__ import annotations

import argparse
import json
import os
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "0")

import numpy as np  # noqa: E402

from armpose_ros.fitting import PoseFitter  # noqa: E402
from armpose_ros.inference import PerspectiveGeneratorRuntime  # noqa: E402
from armpose_ros.kinematics import wrap_angle  # noqa: E402
from armpose_ros.tool import TOOLS  # noqa: E402

PAPER_TABLE_II = {  # link: {visibility %: RMSE deg}
    1: {30: 6.7, 50: 2.7, 70: 2.2}, 2: {30: 10.2, 50: 3.9, 70: 3.1}, 3: {30: 12.2, 50: 6.8, 70: 6.1},
    4: {30: 41.2, 50: 16.1, 70: 7.4}, 5: {30: 34.1, 50: 10.1, 70: 6.1}, 6: {30: 88.7, 50: 56.7, 70: 22.1},
}
BINS = {"30": (0.20, 0.40), "50": (0.40, 0.60), "70": (0.60, 0.80), ">90": (0.90, 1.01)}
MODES = ("paper", "refine", "refine_depth")  # refine_depth: refine with the camera's depth axis weighted 0.3
DEPTH_WEIGHT = 0.3
# |cos| of the angle between a joint's axis and the camera ray to the joint: near 0 the joint turns the links
# after it in a plane that holds the line of sight (they move in depth, seen foreshortened); near 1 they move
# across the image
VIEW_BINS = ((0.0, 0.2), (0.2, 0.4), (0.4, 0.6), (0.6, 0.8), (0.8, 1.0001))
TEST_SEED_BASE = 1_000_003  # training uses small seeds; evaluation seeds are disjoint by construction


def error_over_sigma(errors_deg: np.ndarray, sigma_q_rad: np.ndarray) -> np.ndarray:
    """|error| / sigma_q per image and joint (errors in degrees, sigma_q in radians as the fitter gives it)."""
    return np.abs(np.asarray(errors_deg, dtype=float)) / np.degrees(np.maximum(np.asarray(sigma_q_rad, float), 1e-12))


class TestRenderer:
    """Renders full 640x480 camera images with the training randomization, at given or random poses."""

    def __init__(self, tool: str, seed: int, config=None, overrides: dict | None = None):
        from armpose_ros.paths import data_file
        from offline.sim.datagen import SampleGenerator, prepare
        from offline.sim.randomization import load_config

        cfg = load_config(config or data_file("config", "datagen.yaml"),
                          {**(overrides or {}), "render": {"width": 640, "height": 480, "crop": "full", "tool": tool}})
        self.gen = SampleGenerator(prepare(cfg), seed)

    def make(self, index: int, q=None) -> dict:
        return self.gen.make(index, q=q)

    def close(self):
        self.gen.close()


def make_fitters(md, calibrated: bool = True) -> dict[str, PoseFitter]:
    """The evaluated fit modes for a model, with its calibration (``offline.evaluation.calibrate``) unless told not."""
    from armpose_ros.fitting import camera_depth_metric

    kp = md.keypoints
    metric = {"refine_depth": camera_depth_metric(md.camera.T_base_camera, DEPTH_WEIGHT)}
    return {m: PoseFitter(md.robot, kp.P_initial, kp.labels, md.T_V, mode=m.split("_")[0], allow_unobserved=True,
                          residual_metric=metric.get(m), sigma_scale=md.sigma_scale(m) if calibrated else 1.0)
            for m in MODES}


def sweep_poses(model, rng, step_deg: float = 1.0, checker=None) -> tuple[np.ndarray, np.ndarray]:
    """For each joint: its range in ``step_deg`` steps, the other joints random (valid poses)."""
    qs, joint = [], []
    for j in range(model.dof):
        for a in np.arange(np.degrees(model.lower[j]), np.degrees(model.upper[j]) + 1e-9, step_deg):
            for _ in range(50):
                q = checker.sample_one(rng) if checker is not None else model.random_poses(1, rng)[0]
                q[j] = np.radians(a)
                if checker is None or checker.valid(q[None])[0]:
                    break
            qs.append(q)
            joint.append(j)
    return np.array(qs), np.array(joint)


def run_set(runtime, fitters, renderer, indices, qs=None, batch: int = 16, progress=True) -> dict:
    """Render, infer and fit a set; returns truth, estimates per mode, visibility and timings."""
    from tqdm import tqdm

    n = len(indices)
    dof = fitters["paper"].model.dof
    out = {"q_true": np.zeros((n, dof)), "visibility": np.zeros((n, 7)),
           "q": {m: np.zeros((n, dof)) for m in fitters}, "confidence": {m: np.zeros((n, dof)) for m in fitters},
           "sigma_q": {m: np.zeros((n, dof)) for m in fitters},
           "t": {"render": [], "preprocess": [], "onnx": [], "fovea": [], **{f"fit_{m}": [] for m in fitters}}}
    q_prev = {m: None for m in fitters}
    bar = tqdm(total=n, desc="evaluating", disable=not progress, mininterval=5)
    for b0 in range(0, n, batch):
        ids = range(b0, min(n, b0 + batch))
        xs, ims = [], []
        for i in ids:
            t = time.perf_counter()
            s = renderer.make(int(indices[i]), q=None if qs is None else qs[i])
            out["t"]["render"].append(time.perf_counter() - t)
            out["q_true"][i], out["visibility"][i] = s["q"], s["visibility"]
            ims.append(s["image"])
            t = time.perf_counter()
            xs.append(runtime.preprocess(s["image"]))
            out["t"]["preprocess"].append(time.perf_counter() - t)
        t = time.perf_counter()
        clouds = runtime.run(np.concatenate(xs))
        out["t"]["onnx"].append((time.perf_counter() - t) / len(xs))
        any_fitter = next(iter(fitters.values()))
        P = np.stack([any_fitter.average_views(c) for c in clouds])
        if runtime.fovea is not None:
            t = time.perf_counter()
            P = runtime.fovea.refine(ims, P)[0]
            out["t"]["fovea"].append((time.perf_counter() - t) / len(xs))
        for k, i in enumerate(ids):
            for m, f in fitters.items():
                t = time.perf_counter()
                r = f.fit(P[k], q_ref=None)
                out["t"][f"fit_{m}"].append(time.perf_counter() - t)
                out["q"][m][i], out["confidence"][m][i], out["sigma_q"][m][i] = r.q, r.confidence, r.sigma_q
                q_prev[m] = r.q
        bar.update(len(xs))
    bar.close()
    return out


def angle_errors(q, q_true) -> np.ndarray:
    return np.degrees(np.abs(wrap_angle(q - q_true)))


def table_ii(errors: np.ndarray, visibility: np.ndarray, half_turn: np.ndarray | None = None) -> dict:
    """Table II: per link (1-6) and visibility bin, the RMSE (deg) of the joint that moves the link, the count
    and the paper's value; with ``half_turn`` (bool per image) also the share of the cell's images it marks."""
    table = {}
    for link in range(1, 7):
        vis = visibility[:, link]
        table[link] = {}
        for name, (lo, hi) in BINS.items():
            sel = (vis >= lo) & (vis < hi)
            e = errors[sel, link - 1]
            cell = {"rmse": float(np.sqrt(np.mean(e ** 2))) if sel.any() else None, "count": int(sel.sum()),
                    "paper": PAPER_TABLE_II[link].get(int(name)) if name.isdigit() else None}
            if half_turn is not None:
                cell["half_turn_fraction"] = float(half_turn[sel].mean()) if sel.any() else None
            table[link][name] = cell
    return table


def twin_resolved_errors(model, q, q_true) -> np.ndarray:
    """Angle errors (deg) of the estimate or of its wrist twin (``RobotModel.wrist_flip``: the same flange and
    tool, links 4-5 a few mm apart), whichever is nearer the truth on joints 4-6: what the fault monitor
    compares with the encoder.  The plain errors when the robot has no such twin."""
    e = angle_errors(q, q_true)
    if not model.has_wrist_flip:
        return e
    out = e.copy()
    for i in range(len(q)):
        tw = model.wrist_flip(q[i])
        if tw is not None:
            et = angle_errors(tw, q_true[i])
            if et[3:].max() < e[i, 3:].max():
                out[i] = et
    return out


def add_metrics(model, P_initial, labels, q, q_true) -> dict:
    """ADD: mean distance (mm) of the keypoints posed at the estimate and at the truth; AUC over 0-100 mm."""
    d = np.linalg.norm(model.pose_points(q, P_initial, labels) - model.pose_points(q_true, P_initial, labels),
                       axis=-1).mean(-1) * 1000
    th = np.linspace(0, 100, 201)
    acc = (d[None] <= th[:, None]).mean(1)
    return {"ADD_mean_mm": float(d.mean()), "ADD_median_mm": float(np.median(d)),
            "ADD_AUC_0_100mm": float(np.trapezoid(acc, th) / 100.0)}


def monitor_errors(model, q, q_true) -> np.ndarray:
    """Angle errors (deg) the fault monitor sees on a healthy encoder: of the estimate and its image twins
    (``RobotModel.image_twins``: the wrist twin and the shoulder's near-twin) the one nearest the truth, chosen
    as the monitor chooses (``armpose_ros.monitor.nearest_twin``)."""
    from armpose_ros.monitor import nearest_twin

    return np.degrees(np.stack([nearest_twin(np.asarray(a, float), np.asarray(b, float), model.image_twins)[1]
                                for a, b in zip(q, q_true, strict=True)]))


WARN_EXCEED = 0.05  # a WARN threshold is exceeded by at most this fraction of the frames it checks (healthy)
ERROR_EXCEED = 0.01  # an ERROR threshold by at most this fraction


def suggest_thresholds(errors, confidence, floor_deg=(2.0, 2.0, 2.0, 3.0, 3.0, 5.0), warn_exceed=WARN_EXCEED,
                       error_exceed=ERROR_EXCEED, min_frames: int = 50, config=None) -> dict:
    """Per-joint WARN / ERROR thresholds (deg) for the fault monitor from the errors it would see on healthy
    encoders (``monitor_errors``) and the estimates' confidences: WARN = the smallest whole degree (at least a
    floor) that at most ``warn_exceed`` of the frames able to check it (``MonitorConfig.checkable``) exceed,
    ERROR = the smallest above WARN that at most ``error_exceed`` exceed; each needs ``min_frames`` frames
    able to check it (else 90 / 180 deg: no useful check).  Percentiles, not multiples of an RMSE: the errors
    are heavy-tailed.  Persistence then demands the excess in every checked frame for ``persistence_s``."""
    from armpose_ros.monitor import MonitorConfig

    e = np.asarray(errors, dtype=float)
    c = np.asarray(confidence, dtype=float)
    dof = e.shape[1]
    names = tuple(f"j{j}" for j in range(dof))
    cfg = config or MonitorConfig(names, (1.0,) * dof, (2.0,) * dof)
    T = np.arange(1.0, 181.0)

    def rates(j):
        chk = cfg.checkable(c[:, j, None], T[None, :])  # (N, T)
        n = chk.sum(0)
        exceed = (chk & (e[:, j, None] > T[None, :])).sum(0) / np.maximum(n, 1)
        return n, exceed

    warn, error, info = [], [], []
    for j in range(dof):
        n, ex = rates(j)
        ok_w = (T >= floor_deg[j]) & (T <= 90) & (n >= min_frames) & (ex <= warn_exceed)
        w = float(T[ok_w][0]) if ok_w.any() else 90.0
        ok_e = (T > w) & (n >= min_frames) & (ex <= error_exceed)
        er = float(T[ok_e][0]) if ok_e.any() else 180.0
        iw, ie = int(w) - 1, int(er) - 1
        warn.append(w)
        error.append(er)
        info.append({"warn_checked_fraction": float(n[iw] / len(e)), "warn_exceeded_fraction": float(ex[iw]),
                     "error_checked_fraction": float(n[ie] / len(e)), "error_exceeded_fraction": float(ex[ie])})
    return {"rule": f"WARN = the smallest whole degree >= a floor exceeded by at most {warn_exceed:.0%} of the "
                    f"healthy frames confident enough to check it (P(|error| < threshold) >= {cfg.min_confidence}); "
                    f"ERROR = the smallest above WARN exceeded by at most {error_exceed:.0%}; errors of the "
                    f"image twin nearest the truth",
            "min_confidence": cfg.min_confidence, "floor_deg": list(floor_deg),
            "warn_threshold_deg": warn, "error_threshold_deg": error, "per_joint": info}


def threshold_rows(th: dict) -> list[str]:
    """The markdown rows of the suggested thresholds and how many frames check / exceed them."""
    pj = th["per_joint"]
    rows = [("WARN (deg)", th["warn_threshold_deg"], 0), ("frames able to check WARN",
            [x["warn_checked_fraction"] for x in pj], 2), ("of those above WARN",
            [x["warn_exceeded_fraction"] for x in pj], 3), ("ERROR (deg)", th["error_threshold_deg"], 0),
            ("frames able to check ERROR", [x["error_checked_fraction"] for x in pj], 2),
            ("of those above ERROR", [x["error_exceeded_fraction"] for x in pj], 3)]
    return [f"| {name} | " + " | ".join(_f(v, d) for v in vals) + " |" for name, vals, d in rows]


def view_cosines(fitter: PoseFitter, T_base_camera, q) -> np.ndarray:
    """(N, dof) |cos| of the angle between each joint's axis and the camera ray to its origin, at poses q (N, dof)."""
    c = np.asarray(T_base_camera, dtype=float)[:3, 3]
    out = np.empty(np.shape(q))
    for i, qi in enumerate(np.asarray(q, dtype=float)):
        R, t = fitter.fk(qi)
        axes = np.einsum("jab,jb->ja", R, fitter.axes)
        ray = t - c
        out[i] = np.abs(np.einsum("ja,ja->j", axes, ray)) / np.linalg.norm(ray, axis=1)
    return out


def by_view_angle(errors: np.ndarray, cosines: np.ndarray) -> dict:
    """Per-joint RMSE / MAE / count of errors (N, dof) in the :data:`VIEW_BINS` of the view cosines (N, dof)."""
    rows = []
    for lo, hi in VIEW_BINS:
        sel = (cosines >= lo) & (cosines < hi)
        rows.append({"cos": [lo, min(hi, 1.0)], "count": sel.sum(0).tolist(),
                     "rmse_deg": [float(np.sqrt(np.mean(errors[sel[:, j], j] ** 2))) if sel[:, j].any() else None
                                  for j in range(errors.shape[1])],
                     "mae_deg": [float(errors[sel[:, j], j].mean()) if sel[:, j].any() else None
                                 for j in range(errors.shape[1])]})
    return {"bins": rows}


def timing_ms(t: list) -> dict:
    a = np.asarray(t) * 1000
    return {"p50": float(np.percentile(a, 50)), "p99": float(np.percentile(a, 99)), "mean": float(a.mean())}


def onnx_vs_torch_ms(runtime, ckpt: Path | None, n: int = 50) -> dict:
    """Per-image latency of onnxruntime (2 threads) and PyTorch eager on the same input."""
    x = np.random.default_rng(0).normal(size=(1,) + tuple(runtime.session.get_inputs()[0].shape[1:]))
    x = x.astype(np.float32)
    res = {}
    for _ in range(5):
        runtime.run(x)
    t = []
    for _ in range(n):
        t0 = time.perf_counter()
        runtime.run(x)
        t.append(time.perf_counter() - t0)
    res["onnxruntime_ms"] = timing_ms(t)
    net_cfg = ((runtime.metadata.extra.get("training") or {}).get("net"))
    if (ckpt is not None and Path(ckpt).is_file()) or net_cfg:
        import torch

        from offline.learn.network import NetConfig, build_network

        if ckpt is not None and Path(ckpt).is_file():
            state = torch.load(ckpt, weights_only=False)
            # v0 checkpoints predate `head`
            net = build_network(NetConfig.from_dict({"head": "regression", **state["cfg"]}))
            net.load_state_dict(state["net"])
            res["torch_weights"] = "checkpoint"
        else:  # the checkpoint is not shipped: the same architecture (metadata), untrained; eager time is the same
            torch.manual_seed(0)
            net = build_network(NetConfig.from_dict(net_cfg))
            res["torch_weights"] = "same architecture (model metadata), untrained: the checkpoint is not shipped"
        net.eval()
        torch.set_num_threads(2)
        xt = torch.from_numpy(x)
        with torch.no_grad():
            for _ in range(5):
                net(xt)
            t = []
            for _ in range(n):
                t0 = time.perf_counter()
                net(xt)
                t.append(time.perf_counter() - t0)
        res["torch_eager_fp32_ms"] = timing_ms(t)
    return res


def evaluate(model_path: Path, out_dir: Path, n_random: int = 6000, sweep_step: float = 1.0, quick: bool = False,
             seed: int = TEST_SEED_BASE, progress: bool = True, torch_checkpoint: Path | None = None) -> dict:
    from offline.sim.poses import PoseChecker

    runtime = PerspectiveGeneratorRuntime(model_path, threads=2)
    md = runtime.metadata
    kp = md.keypoints
    fitters = make_fitters(md)
    tool = md.tool.name
    renderer = TestRenderer(tool, seed)
    checker = PoseChecker(tool)
    rng = np.random.default_rng(seed)
    t_start = time.time()
    q_sweep, j_sweep = sweep_poses(md.robot, rng, sweep_step, checker)
    if quick:
        sel = np.concatenate([np.flatnonzero(j_sweep == j)[::max(1, int(60 / sweep_step))] for j in range(6)])
        q_sweep, j_sweep = q_sweep[sel], j_sweep[sel]
    sweep = run_set(runtime, fitters, renderer, np.arange(len(q_sweep)) + 10_000_000, q_sweep, progress=progress)
    # the random set also through the refinement's reference solver (scipy), to show the default one agrees
    reference = PoseFitter(md.robot, kp.P_initial, kp.labels, md.T_V, mode="refine", allow_unobserved=True,
                           sigma_scale=md.sigma_scale("refine"), refine_solver="scipy")
    rand = run_set(runtime, {**fitters, "refine_scipy": reference}, renderer, np.arange(n_random), None,
                   progress=progress)
    renderer.close()
    # with and without the tool: the first images of the random set again, each other tool on the flange
    # (same seeds, so the same poses and scenes where the tool's pose checker allows them)
    n_tool = max(1, n_random // 3)
    other_tools = {}
    for other in TOOLS:
        if other != tool:
            r_other = TestRenderer(other, seed)
            other_tools[other] = run_set(runtime, fitters, r_other, np.arange(n_tool), None, progress=progress)
            r_other.close()

    # lighting: the same images again with every light casting shadows (the same scenes: the shadow draw is
    # made either way), which a real cell has and the training renders may not
    r_shadow = TestRenderer(tool, seed, overrides={"lights": {"shadow_prob": 1.0}})
    shadowed = run_set(runtime, fitters, r_shadow, np.arange(n_tool), None, progress=progress)
    r_shadow.close()

    report = {"model": model_path.name, "tool": tool, "keypoints": len(kp), "quick": quick, "seed": seed,
              "n_sweep": int(len(q_sweep)), "n_random": int(n_random), "sweep_step_deg": sweep_step,
              "modes": {}}
    # the errors the fault monitor sees (image twins resolved, the twin nearest the truth), per mode
    e_mon_modes = {m: monitor_errors(md.robot, rand["q"][m], rand["q_true"]) for m in MODES}
    for m in MODES:
        e_sw = angle_errors(sweep["q"][m], sweep["q_true"])
        e_rd = angle_errors(rand["q"][m], rand["q_true"])
        sweep_rmse = [float(np.sqrt(np.mean(e_sw[j_sweep == j, j] ** 2))) for j in range(6)]
        table = table_ii(e_rd, rand["visibility"])
        conf = rand["confidence"][m] >= 0.5  # "confident": more likely than not within the tolerance (2 deg)
        confident = [float(np.sqrt(np.mean(e_rd[conf[:, j], j] ** 2))) if conf[:, j].any() else None
                     for j in range(6)]
        e_tw = twin_resolved_errors(md.robot, rand["q"][m], rand["q_true"])
        report["modes"][m] = {
            **tool_summary(md, rand, m),  # RMSE, median, twin resolved, > 90 %, mean confidence, ADD
            # the confident estimates (confidence >= 0.5), the wrist twin nearer the truth
            "random_mae_twin_resolved_confident_deg": [float(e_tw[conf[:, j], j].mean()) if conf[:, j].any()
                                                       else None for j in range(6)],
            "random_median_twin_resolved_confident_deg": [float(np.median(e_tw[conf[:, j], j]))
                                                          if conf[:, j].any() else None for j in range(6)],
            "random_p95_twin_resolved_confident_deg": [float(np.percentile(e_tw[conf[:, j], j], 95))
                                                       if conf[:, j].any() else None for j in range(6)],
            "sweep_rmse_deg": sweep_rmse,
            "sweep_median_deg": [float(np.median(e_sw[j_sweep == j, j])) for j in range(6)],
            "random_rmse_confident_deg": confident,
            "random_confident_fraction": conf.mean(0).tolist(),
            # calibration check: the confidence claims P(|error| < tolerance); a calibrated sigma_q gives
            # median |error| / sigma_q = 0.674 (Gaussian) and a mean confidence near the fraction within tolerance
            "sigma_scale": fitters[m].sigma_scale.tolist(),
            "error_over_sigma_median": np.median(error_over_sigma(e_tw, rand["sigma_q"][m]), 0).tolist(),
            "within_tolerance_fraction": (e_tw < np.degrees(fitters[m].angle_tolerance)).mean(0).tolist(),
            "random_mae_deg": e_rd.mean(0).tolist(),
            "table_II": table,
            # the same cells with the image twins resolved (the twin nearest the truth, as the fault monitor
            # compares), and the share of each cell read with joint 1 half a turn off (the shoulder's near-twin)
            "table_II_twins_resolved": table_ii(e_mon_modes[m], rand["visibility"], half_turn=e_rd[:, 0] > 90.0),
            "fit_ms": timing_ms(rand["t"][f"fit_{m}"]),
        }
    report["tools"] = {"mode": "refine", "trained_with": tool, "images": n_tool,
                       "sets": {t: tool_summary(md, _head(s, n_tool), "refine")
                                for t, s in {tool: rand, **other_tools}.items()}}
    report["shadows"] = {"mode": "refine", "images": n_tool, "trained_shadow_prob": trained_shadow_prob(md),
                         "sets": {"as configured": tool_summary(md, _head(rand, n_tool), "refine"),
                                  "cast shadows": tool_summary(md, shadowed, "refine")}}
    report["view_angle"] = {"mode": "refine", **by_view_angle(
        twin_resolved_errors(md.robot, rand["q"]["refine"], rand["q_true"]),
        view_cosines(fitters["refine"], md.camera.T_base_camera, rand["q_true"]))}
    report["suggested_thresholds"] = {"mode": "refine", **suggest_thresholds(e_mon_modes["refine"],
                                                                             rand["confidence"]["refine"])}
    report["refine_solver"] = solver_agreement(md.robot, rand, "refine", "refine_scipy",
                                               fitters["refine"].refine_solver)
    report["timing_ms"] = {k: timing_ms(v) for k, v in rand["t"].items() if v}
    report["onnx_vs_torch"] = onnx_vs_torch_ms(runtime, torch_checkpoint)
    report["seconds"] = time.time() - t_start
    report["cpu"] = cpu_description()
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "evaluation.json").write_text(json.dumps(report, indent=1))
    plot_fig9(sweep, j_sweep, out_dir / "fig9_sweep.png")
    (out_dir / "evaluation.md").write_text(markdown(report))
    np.savez_compressed(out_dir / "evaluation_raw.npz", sweep_q_true=sweep["q_true"], sweep_joint=j_sweep,
                        **{f"sweep_q_{m}": sweep["q"][m] for m in MODES},
                        rand_q_true=rand["q_true"], rand_visibility=rand["visibility"],
                        **{f"rand_q_{m}": rand["q"][m] for m in MODES},
                        **{f"rand_confidence_{m}": rand["confidence"][m] for m in MODES})
    return report


def cpu_description() -> str:
    """The CPU model and core count, for the timings (the development machines have differed between sessions)."""
    from benchmarks.machine import cpu_name  # run from the repository root, as the training commands are

    return f"{cpu_name()}, {os.cpu_count()} cores"


def solver_agreement(model, rand: dict, mode: str, reference: str, solver: str) -> dict:
    """The same clouds fitted by the refinement's default solver and by its reference: angle differences and RMSE."""
    d = angle_errors(rand["q"][mode], rand["q"][reference])
    out = {"solver": solver, "reference": "scipy.optimize.least_squares (trf)", "images": int(len(d)),
           "abs_diff_deg": {f"p{p}": np.percentile(d, p, axis=0).tolist() for p in (50, 90, 99)},
           "abs_diff_max_deg": d.max(0).tolist(),
           "fraction_within_0.1_deg": (d < 0.1).mean(0).tolist()}
    for name, key in (("default_fit", mode), ("reference_fit", reference)):
        e = angle_errors(rand["q"][key], rand["q_true"])
        et = twin_resolved_errors(model, rand["q"][key], rand["q_true"])
        out[name] = {"rmse_deg": np.sqrt(np.mean(e ** 2, 0)).tolist(),
                     "rmse_twin_resolved_deg": np.sqrt(np.mean(et ** 2, 0)).tolist(),
                     "fit_ms": timing_ms(rand["t"][f"fit_{key}"])}
    return out


def trained_shadow_prob(md) -> float | None:
    """The share of training renders with cast shadows, as the model's metadata recorded its data (None: unknown)."""
    cfg = (md.extra.get("training") or {}).get("datagen_config")
    v = ((cfg or {}).get("lights") or {}).get("shadow_prob", 0.0 if cfg else None)  # the key came with its default 0
    return None if v is None else float(v)


def _head(s: dict, n: int) -> dict:
    """The first ``n`` images of a :func:`run_set` result (timings dropped)."""
    return {"q_true": s["q_true"][:n], "visibility": s["visibility"][:n],
            **{k: {m: a[:n] for m, a in s[k].items()} for k in ("q", "confidence", "sigma_q")}}


def tool_summary(md, s: dict, mode: str) -> dict:
    """Per-joint errors of one set in one fit mode (for the with / without the tool comparison)."""
    kp = md.keypoints
    e = angle_errors(s["q"][mode], s["q_true"])
    e_tw = twin_resolved_errors(md.robot, s["q"][mode], s["q_true"])
    vis90 = s["visibility"][:, 1:7] >= 0.9
    return {"images": int(len(e)), "random_rmse_deg": np.sqrt((e ** 2).mean(0)).tolist(),
            "random_median_deg": np.median(e, 0).tolist(),
            "random_rmse_twin_resolved_deg": np.sqrt((e_tw ** 2).mean(0)).tolist(),
            "random_mae_twin_resolved_deg": e_tw.mean(0).tolist(),
            "gt90_rmse_twin_resolved_deg": [float(np.sqrt(np.mean(e_tw[vis90[:, j], j] ** 2)))
                                            if vis90[:, j].any() else None for j in range(e.shape[1])],
            "confidence_mean": s["confidence"][mode].mean(0).tolist(),
            **add_metrics(md.robot, kp.P_initial, kp.labels, s["q"][mode], s["q_true"])}


def plot_fig9(sweep: dict, j_sweep: np.ndarray, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 3, figsize=(12, 7.5))
    for j, ax in enumerate(axes.ravel()):
        sel = j_sweep == j
        true = np.degrees(sweep["q_true"][sel, j])
        for m, c in (("paper", "tab:orange"), ("refine", "tab:blue")):
            pred = true + np.degrees(wrap_angle(sweep["q"][m][sel, j] - sweep["q_true"][sel, j]))
            ax.plot(true, pred, ".", ms=2.5, color=c, label=m, alpha=0.7)
        lim = [true.min(), true.max()]
        ax.plot(lim, lim, "k-", lw=0.8, label="gradient 1")
        ax.set_title(f"({'abcdef'[j]}) theta{j + 1}")
        ax.set_xlabel("expected (deg)")
        ax.set_ylabel("predicted (deg)")
        ax.grid(True, alpha=0.3)
    axes[0, 0].legend(loc="upper left", fontsize=8)
    fig.suptitle("Fig. 9: predicted against expected joint angles (sweep, 1 deg steps, others random)")
    fig.tight_layout()
    fig.savefig(png, dpi=90)
    plt.close(fig)


def _f(v, nd=1):
    return "–" if v is None else f"{v:.{nd}f}"


def _summary_rows(label: str, t: dict, gt90: bool) -> list[str]:
    """Markdown rows of one :func:`tool_summary` (one row per figure, ADD beside the RMSE)."""
    rows = [("RMSE", "random_rmse_twin_resolved_deg"), ("MAE", "random_mae_twin_resolved_deg"),
            *([("RMSE, link visibility > 90 %", "gt90_rmse_twin_resolved_deg")] if gt90 else []),
            ("median, plain", "random_median_deg"), ("mean confidence", "confidence_mean")]
    return [f"| {label} | {t['images']} | {row} | " + " | ".join(_f(v, 2) for v in t[key])
            + (f" | {t['ADD_mean_mm']:.1f} |" if row == "RMSE" else " | |") for row, key in rows]


def table_ii_twins_markdown(r: dict, mode: str = "refine") -> list[str]:
    """The Table II cells again with the image twins resolved (reports from before it lack them: no lines)."""
    t2 = r["modes"].get(mode, {}).get("table_II_twins_resolved")
    if not t2:
        return []
    lines = ["", f"### The same cells with the image twins resolved ({mode})", "",
             "The twin nearest the truth: the wrist twin (above) and the shoulder's near-twin (joint 1 + 180 deg, "
             "joint 2 -> -180 deg - joint 2, joint 3 negated; `RobotModel.shoulder_twin`), which a single image with "
             "link 1 hidden shows almost the same. This is what the fault monitor compares with an encoder, not a "
             "result to set against the paper's. Cells: RMSE (count), then the share of the cell's images read "
             "with joint 1 half a turn off (error above 90 deg).", "",
             "| link | 30 % | 50 % | 70 % | >90 % |", "|---|---|---|---|---|"]
    for link in range(1, 7):
        t = t2[str(link)] if str(link) in t2 else t2[link]
        cells = [f"{_f(c['rmse'])} ({c['count']}), {_f(100 * c['half_turn_fraction'])} %"
                 if c.get("half_turn_fraction") is not None else f"{_f(c['rmse'])} ({c['count']})"
                 for c in (t[name] for name in BINS)]
        lines.append(f"| {link} | " + " | ".join(cells) + " |")
    return lines


def markdown(r: dict) -> str:
    lines = [f"# Evaluation of `{r['model']}`", "",
             f"Tool `{r['tool']}`, {r['keypoints']} keypoints; {r['n_sweep']} sweep images "
             f"({r['sweep_step_deg']} deg steps) and {r['n_random']} random images, 640x480, rendered fresh with the "
             f"training randomization from evaluation seeds (base {r['seed']}) never used in training; every image "
             "went through the runtime path (crop + resize, onnxruntime, pose estimator, optimizer)."
             + (" **Quick variant (CI): small sample, figures are not meaningful.**" if r["quick"] else ""), ""]
    lines += ["## Per-joint RMSE (deg)", "", "| set | mode | A1 | A2 | A3 | A4 | A5 | A6 |", "|---|---|" + "---:|" * 6]
    rows = [("sweep", "sweep_rmse_deg"), ("random", "random_rmse_deg"), ("random MAE", "random_mae_deg"),
            ("random median", "random_median_deg"), ("sweep median", "sweep_median_deg"),
            ("random, confidence >= 0.5", "random_rmse_confident_deg"),
            ("random, wrist twin resolved", "random_rmse_twin_resolved_deg"),
            ("random MAE, wrist twin resolved", "random_mae_twin_resolved_deg"),
            ("link visibility > 90 %, wrist twin resolved", "gt90_rmse_twin_resolved_deg"),
            ("random MAE, confidence >= 0.5, wrist twin resolved", "random_mae_twin_resolved_confident_deg"),
            ("random median, confidence >= 0.5, wrist twin resolved", "random_median_twin_resolved_confident_deg"),
            ("random 95th percentile, confidence >= 0.5, wrist twin resolved",
             "random_p95_twin_resolved_confident_deg"),
            ("fraction with confidence >= 0.5", "random_confident_fraction"),
            ("sigma_q scale (the model's calibration)", "sigma_scale"),
            ("median abs error / sigma_q (0.67 when calibrated)", "error_over_sigma_median"),
            ("mean confidence", "confidence_mean"),
            ("fraction within the confidence's tolerance (2 deg), twin resolved", "within_tolerance_fraction")]
    for m in MODES:
        mm = r["modes"][m]
        for label, key in rows:
            if key in mm:  # older reports lack the twin rows
                lines.append(f"| {label} | {m} | " + " | ".join(_f(v, 2) for v in mm[key]) + " |")
    lines += ["", "Wrist twin: joint 4 + 180 deg, joint 5 negated, joint 6 + 180 deg puts the flange and the tool "
              "exactly where the estimate has them and moves links 4-5 by 4-7 mm (mean over their surface), so the "
              "image hardly tells the two apart; the fault monitor compares the encoder with the nearer one. The "
              "rows above without that note are the plain errors, comparable with the paper's.", "",
              "![Fig. 9](fig9_sweep.png)", ""]
    lines += ["## Table II: RMSE (deg) by visibility of the joint's link", "",
              "Bins: 30 = [20, 40) %, 50 = [40, 60) %, 70 = [60, 80) %, >90 = [90, 100] %. Cells: ours (count) "
              "/ paper.", "", "| link | mode | 30 % | 50 % | 70 % | >90 % |", "|---|---|---|---|---|---|"]
    for link in range(1, 7):
        for m in MODES:
            t = r["modes"][m]["table_II"][str(link)] if str(link) in r["modes"][m]["table_II"] else \
                r["modes"][m]["table_II"][link]
            cells = []
            for name in BINS:
                c = t[name]
                cells.append(f"{_f(c['rmse'])} ({c['count']})" + (f" / {c['paper']}" if c["paper"] else ""))
            lines.append(f"| {link} | {m} | " + " | ".join(cells) + " |")
    lines += table_ii_twins_markdown(r)
    lines += ["", "## ADD (keypoints posed at the estimate vs the truth)", "", "| mode | mean (mm) | median (mm) | "
              "AUC 0-100 mm |", "|---|---:|---:|---:|"]
    for m in MODES:
        mm = r["modes"][m]
        lines.append(f"| {m} | {mm['ADD_mean_mm']:.1f} | {mm['ADD_median_mm']:.1f} | {mm['ADD_AUC_0_100mm']:.3f} |")
    tl = r.get("tools")
    if tl:
        lines += ["", f"## With and without the tool ({tl['mode']})", "",
                  f"The model was trained with the tool `{tl['trained_with']}`. The first {tl['images']} random "
                  "images again (same seeds: the same poses and scenes where the tool allows them), rendered with "
                  "each tool on the flange; joint angle errors in deg, wrist twin resolved unless said.", "",
                  "| tool | images | row | A1 | A2 | A3 | A4 | A5 | A6 | ADD mean (mm) |",
                  "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|"]
        for name, t in tl["sets"].items():
            label = f"`{name}`" + (" (trained)" if name == tl["trained_with"] else "")
            lines += _summary_rows(label, t, gt90=True)
    sh = r.get("shadows")
    if sh:
        trained = sh.get("trained_shadow_prob")
        lines += ["", f"## With and without cast shadows ({sh['mode']})", "",
                  f"The first {sh['images']} random images again, every light casting shadows (the same poses and "
                  "scenes; " + ("the training renders had none" if trained == 0 else
                                f"training renders with shadows: {trained:.0%}" if trained is not None else
                                "the training data's shadows are not recorded") + "); joint angle errors in deg, "
                  "wrist twin resolved unless said.", "",
                  "| lighting | images | row | A1 | A2 | A3 | A4 | A5 | A6 | ADD mean (mm) |",
                  "|---|---:|---|---:|---:|---:|---:|---:|---:|---:|"]
        for name, t in sh["sets"].items():
            lines += _summary_rows(name, t, gt90=False)
    va = r.get("view_angle")
    if va:
        lines += ["", f"## Error by viewing direction ({va['mode']}, random set, wrist twin resolved)", "",
                  "|cos| of the angle between each joint's axis and the camera ray to the joint, at the true pose: "
                  "near 0 the joint turns the links after it in a plane that holds the line of sight, so they move "
                  "in depth and the image shows them foreshortened; near 1 they move across the image. "
                  "Cells: RMSE / MAE deg (count).", "",
                  "| abs(cos) | A1 | A2 | A3 | A4 | A5 | A6 |", "|---|---|---|---|---|---|---|"]
        for b in va["bins"]:
            lines.append(f"| {b['cos'][0]:.1f}-{b['cos'][1]:.1f} | " + " | ".join(
                f"{_f(r_)} / {_f(m_)} ({n})" if n else "-"
                for r_, m_, n in zip(b["rmse_deg"], b["mae_deg"], b["count"], strict=True)) + " |")
    th = r.get("suggested_thresholds")
    if th:
        lines += ["", "## Fault-monitor thresholds derived from this evaluation", "", th["rule"] + ":", "",
                  "| | A1 | A2 | A3 | A4 | A5 | A6 |", "|---|---:|---:|---:|---:|---:|---:|",
                  *threshold_rows(th)]
    sv = r.get("refine_solver")
    if sv:
        a, ref, b = sv["default_fit"], sv["reference"], sv["reference_fit"]
        lines += ["", "## Refinement solver", "",
                  f"The refinement runs the hand-written Levenberg-Marquardt (`refine_solver: {sv['solver']}`) on the "
                  f"Cauchy cost; the {sv['images']} random images were also fitted by the reference, {ref}, from "
                  "the same clouds:", "",
                  "| | A1 | A2 | A3 | A4 | A5 | A6 |", "|---|---:|---:|---:|---:|---:|---:|"]
        for p, v in sv["abs_diff_deg"].items():
            lines.append(f"| abs difference, {p} (deg) | " + " | ".join(_f(x, 3) for x in v) + " |")
        lines.append("| abs difference, max (deg) | " + " | ".join(_f(x, 2) for x in sv["abs_diff_max_deg"]) + " |")
        lines.append("| fraction within 0.1 deg | " + " | ".join(_f(x, 3) for x in sv["fraction_within_0.1_deg"])
                     + " |")
        for name, v in ((sv["solver"], a), ("scipy", b)):
            lines.append(f"| RMSE, {name} (deg) | " + " | ".join(_f(x, 2) for x in v["rmse_deg"]) + " |")
            lines.append(f"| RMSE twin resolved, {name} (deg) | "
                         + " | ".join(_f(x, 2) for x in v["rmse_twin_resolved_deg"]) + " |")
        lines += ["", f"Fit time per frame (estimator, optimizer, refinement, confidence): {sv['solver']} p50 "
                  f"{a['fit_ms']['p50']:.2f} ms, scipy p50 {b['fit_ms']['p50']:.2f} ms."]
    lines += ["", "## Time per frame (ms)", "", f"CPU: {r.get('cpu', 'not recorded')}.", "",
              "| stage | p50 | p99 |", "|---|---:|---:|"]
    for k, v in r["timing_ms"].items():
        lines.append(f"| {k} | {v['p50']:.2f} | {v['p99']:.2f} |")
    for k, v in r["onnx_vs_torch"].items():
        if isinstance(v, dict):
            lines.append(f"| network, batch 1: {k} | {v['p50']:.2f} | {v['p99']:.2f} |")
    if "torch_weights" in r["onnx_vs_torch"]:
        lines += ["", f"PyTorch eager weights: {r['onnx_vs_torch']['torch_weights']}."]
    lines.append("")
    return "\n".join(lines)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--model", type=Path, default=None, help="ONNX model (default: the shipped one)")
    p.add_argument("--out", type=Path, default=Path("reports"))
    p.add_argument("--random", type=int, default=6000, help="random test images (Table II, MAE, ADD)")
    p.add_argument("--step", type=float, default=1.0, help="sweep step (deg)")
    p.add_argument("--quick", action="store_true", help="small variant for CI (60 deg sweep steps, 40 random)")
    p.add_argument("--seed", type=int, default=TEST_SEED_BASE)
    p.add_argument("--torch-checkpoint", type=Path, default=None, help="the .pt of the same network, for timing")
    a = p.parse_args(argv)
    from armpose_ros.paths import data_file

    model = a.model or data_file("models", "kr6r900sixx.onnx")
    n = 40 if a.quick else a.random
    r = evaluate(model, a.out, n, a.step, a.quick, a.seed, torch_checkpoint=a.torch_checkpoint)
    print(markdown(r))


if __name__ == "__main__":
    main()
