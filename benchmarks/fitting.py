"""Micro-benchmark and accuracy table of the pose estimator + optimizer (armpose_ros.fitting).

Not a test.  For each tool's committed keypoint selection (``models/keypoints_<tool>.json``):

* accuracy over ``--poses`` random poses within the joint limits (joints 4 and 6 over their
  whole range; errors wrapped to +-180 deg) with Gaussian noise of 5 mm on every point and 30 %
  of the points replaced by outliers (:func:`armpose_ros.fitting.corrupt`), for the modes
  ``paper`` (estimator + drop-the-worst optimizer), ``refine`` (+ robust joint least squares)
  and ``paper, own-link only`` (``downstream=False``: the paper's eq. (4) literally, each joint
  from its own link's points);
* noise-free recovery (max error), the wrist case (every point of link_5 and link_6 replaced by
  garbage: joints 1-3 error and the confidences), and the calibration of ``sigma_q``
  (RMS of error / sigma_q, 1 if calibrated);
* time per frame of ``PoseFitter.fit`` (estimator + optimizer) and of ``estimate`` alone:
  thread CPU time, for each frame the least of 3 runs (the development machine has 2 cores
  shared with other jobs; single runs vary by +-50 % with their load), then the median, mean,
  90th percentile and minimum over the frames; plus the plain wall-clock mean of single runs.

Writes ``benchmarks/results/fitting.json`` and ``fitting.md``.
Run: ``.venv/bin/python benchmarks/fitting.py`` (about a minute).
"""
from __future__ import annotations

import os

for _v in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_v, "1")  # single-frame fits: threads only add overhead

import argparse  # noqa: E402
import json  # noqa: E402
import platform  # noqa: E402
import sys  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
import numba  # noqa: E402
import scipy  # noqa: E402
from machine import cpu_name  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from armpose_ros.fitting import PoseFitter, corrupt  # noqa: E402
from armpose_ros.kinematics import wrap_angle  # noqa: E402

MODES = {"paper": dict(mode="paper"), "refine": dict(mode="refine"),
         "refine, scipy solver": dict(mode="refine", refine_solver="scipy"),  # the LM refinement's reference
         "paper, own-link only": dict(mode="paper", downstream=False)}


def timed_fits(fitter, clouds, repeats: int = 3, **kw):
    """Results and seconds per cloud: thread CPU time, the least of ``repeats`` runs of the same frame
    (the usual micro-benchmark guard against interference from other jobs on a shared machine)."""
    sec, res = [], []
    for c in clouds:
        best = np.inf
        for _ in range(repeats):
            t0 = time.thread_time()
            r = fitter.fit(c, **kw)
            best = min(best, time.thread_time() - t0)
        sec.append(best)
        res.append(r)
    return res, np.array(sec)


def stats_ms(sec) -> dict:
    ms = np.asarray(sec) * 1e3
    return {"median": round(float(np.median(ms)), 3), "mean": round(float(ms.mean()), 3),
            "p90": round(float(np.percentile(ms, 90)), 3), "min": round(float(ms.min()), 3)}


def bench_tool(tool: str, n_poses: int, seed: int) -> dict:
    from offline.sim.reduction import load_selection
    from offline.sim.robot_mesh import kr6

    desc, _t, _cloud = kr6(tool)
    model = desc.model
    kp, meta = load_selection(ROOT / "models" / f"keypoints_{tool}.json", model)
    P0, lab = kp.P_initial, kp.labels
    rng = np.random.default_rng(seed)
    q = model.random_poses(n_poses, rng)
    clean = model.pose_points(q, P0, lab)
    noisy, _ = corrupt(clean, rng, noise=0.005, outlier_fraction=0.3)
    out = {"tool": tool, "keypoints": int(len(P0)), "dense_count": meta["dense_count"],
           "per_link": {model.links[i]: int(np.sum(lab == i)) for i in np.unique(lab)}, "poses": n_poses,
           "accuracy": {}, "timing_ms": {}}
    for name, kw in MODES.items():
        f = PoseFitter(model, P0, lab, **kw)
        f.fit(noisy[0])  # warm-up
        res, sec = timed_fits(f, noisy)
        E = np.degrees(np.array([wrap_angle(r.q - qi) for r, qi in zip(res, q, strict=True)]))
        S = np.degrees(np.array([r.sigma_q for r in res]))
        out["accuracy"][name] = {
            "rmse_deg": np.sqrt(np.mean(E ** 2, axis=0)).round(4).tolist(),
            "median_abs_deg": np.median(np.abs(E), axis=0).round(4).tolist(),
            "max_abs_deg": np.abs(E).max(axis=0).round(3).tolist(),
            "rms_error_over_sigma": np.sqrt(np.mean((E / np.maximum(S, 1e-9)) ** 2, axis=0)).round(3).tolist(),
            "mean_confidence": np.mean([r.confidence for r in res], axis=0).round(3).tolist(),
            "iterations_mean": round(float(np.mean([r.iterations for r in res])), 2),
            "nfev_mean": round(float(np.mean([r.nfev for r in res])), 2),
        }
        out["timing_ms"][f"fit ({name})"] = stats_ms(sec)
    f = PoseFitter(model, P0, lab)
    sec = []
    for c in noisy:
        best = np.inf
        for _ in range(3):
            t0 = time.thread_time()
            f.estimate(c)
            best = min(best, time.thread_time() - t0)
        sec.append(best)
    out["timing_ms"]["estimate only (no optimizer)"] = stats_ms(sec)
    # wall clock of the default fit, for reference
    t0 = time.perf_counter()
    for c in noisy:
        f.fit(c)
    out["timing_ms"]["fit (refine), wall clock mean"] = round((time.perf_counter() - t0) / n_poses * 1e3, 3)

    # noise-free recovery
    nf = min(n_poses, 200)
    out["noise_free_max_error_rad"] = {
        name: float(max(np.abs(wrap_angle(PoseFitter(model, P0, lab, **kw).fit(clean[i]).q - q[i])).max()
                        for i in range(nf))) for name, kw in MODES.items()}
    # wrist hidden: link_5 and link_6 points replaced by garbage
    nw = min(n_poses, 200)
    wrist = np.isin(model.link_joint[lab], [4, 5])
    bad = noisy[:nw].copy()
    bad[:, wrist] = rng.uniform([-1, -1, 0], [1, 1, 1.4], size=(nw, int(wrist.sum()), 3))
    out["wrist_corrupted"] = {}
    for name in ("paper", "refine"):
        res = [PoseFitter(model, P0, lab, **MODES[name]).fit(c) for c in bad]
        E = np.degrees(np.array([wrap_angle(r.q - qi) for r, qi in zip(res, q[:nw], strict=True)]))
        out["wrist_corrupted"][name] = {
            "poses": nw, "rmse_deg": np.sqrt(np.mean(E ** 2, axis=0)).round(3).tolist(),
            "mean_confidence": np.mean([r.confidence for r in res], axis=0).round(3).tolist(),
            "max_confidence": np.max([r.confidence for r in res], axis=0).round(3).tolist()}
    return out


def markdown(results: dict) -> str:
    J = " | ".join(f"A{i}" for i in range(1, 7))
    env = results["environment"]
    L = ["# Pose estimator + optimizer benchmark", "",
         f"`benchmarks/fitting.py`, {env['date']}; CPU: {env['cpu']} ({env['cores']} cores, shared); "
         f"Python {env['python']}, numpy {env['numpy']}, scipy {env['scipy']}, "
         f"numba {env.get('numba', '?')} (the fit's compiled kernels).", "",
         "Clouds: the committed keypoints at random poses within the joint limits, Gaussian noise 5 mm per "
         "coordinate on every point, 30 % of the points replaced by outliers (half displaced 5-50 cm, half uniform "
         "in the workspace). Errors wrapped to +-180 deg; `PoseFitter` defaults.", ""]
    for r in results["tools"]:
        L += [f"## Tool `{r['tool']}`: {r['keypoints']} keypoints ({100 * r['keypoints'] / r['dense_count']:.2f} % "
              f"of {r['dense_count']})", "", f"RMSE over {r['poses']} poses (deg):", "",
              f"| mode | {J} | iterations | nfev |", "|---|" + "---:|" * 8]
        for name, a in r["accuracy"].items():
            L.append(f"| {name} | " + " | ".join(f"{v:.3f}" for v in a["rmse_deg"])
                     + f" | {a['iterations_mean']:.1f} | {a['nfev_mean']:.1f} |")
        L += ["", "Median absolute error (deg), and RMS of error / sigma_q (1 = calibrated), mean confidence:", "",
              f"| mode | quantity | {J} |", "|---|---|" + "---:|" * 6]
        for name, a in r["accuracy"].items():
            for key, label in (("median_abs_deg", "median abs"), ("rms_error_over_sigma", "RMS err/sigma"),
                               ("mean_confidence", "confidence")):
                L.append(f"| {name} | {label} | " + " | ".join(f"{v:.3f}" for v in a[key]) + " |")
        w = r["wrist_corrupted"]
        L += ["", f"Wrist hidden (every link_5 / link_6 point replaced by garbage), {w['paper']['poses']} poses:", "",
              f"| mode | quantity | {J} |", "|---|---|" + "---:|" * 6]
        for name, a in w.items():
            L.append(f"| {name} | RMSE (deg) | " + " | ".join(f"{v:.2f}" for v in a["rmse_deg"]) + " |")
            L.append(f"| {name} | mean confidence | " + " | ".join(f"{v:.3f}" for v in a["mean_confidence"]) + " |")
        L += ["", "Noise-free recovery, max error (rad): "
              + ", ".join(f"{k} {v:.1e}" for k, v in r["noise_free_max_error_rad"].items()), "",
              "Time per frame (ms; thread CPU time, least of 3 runs per frame, statistics over the frames):", "",
              "| call | median | mean | p90 | min |",
              "|---|---:|---:|---:|---:|"]
        for name, t in r["timing_ms"].items():
            if isinstance(t, dict):
                L.append(f"| {name} | {t['median']:.2f} | {t['mean']:.2f} | {t['p90']:.2f} | {t['min']:.2f} |")
        wall = r["timing_ms"]["fit (refine), wall clock mean"]
        L += ["", f"Wall clock, default `fit` (refine), mean: {wall:.2f} ms.", ""]
    return "\n".join(L)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--poses", type=int, default=500)
    ap.add_argument("--tools", nargs="+", default=["none", "gripper"])
    ap.add_argument("--seed", type=int, default=2024)
    ap.add_argument("--out", default=str(ROOT / "benchmarks" / "results"))
    args = ap.parse_args(argv)
    results = {"environment": {"date": time.strftime("%Y-%m-%d"), "cpu": cpu_name(), "cores": os.cpu_count(),
                               "python": platform.python_version(), "numpy": np.__version__,
                               "scipy": scipy.__version__, "numba": numba.__version__},
               "tools": []}
    for tool in args.tools:
        print(f"benchmarking tool '{tool}' ...", file=sys.stderr, flush=True)
        results["tools"].append(bench_tool(tool, args.poses, args.seed))
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "fitting.json").write_text(json.dumps(results, indent=1) + "\n")
    (out / "fitting.md").write_text(markdown(results))
    print(markdown(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
