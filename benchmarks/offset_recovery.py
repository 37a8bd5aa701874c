"""Offset recovery: how small an encoder offset, present from the first frame, the camera's evidence finds.

Not a test.  The faults a camera backup exists for are the ones an encoder cannot see in itself (a lost
mastering at start-up, a slow drift); the node's evidence check (``armpose_ros.monitor``, ``evidence_*``)
looks for them in the encoder-seeded fit (``Estimator.seeded``) over windows of seconds.  This script:

1. renders scenario trajectories (``offline.bags.scenario``: pick-and-place cycles and smooth work-cell
   motion, moving and still, one randomized scene per trajectory, 640x480 at ``--rate`` Hz) and runs the
   shipped model on every frame as the node does (tracking), then the seeded fit at the true pose and at
   the true pose with an offset of 1, 2, 5, 10, 20 or 45 deg on each joint in turn; cached per trajectory
   in ``data/offset_recovery/``;
2. sets the evidence thresholds: per joint and window, the largest window median of the healthy seeded
   discrepancy on the first ``--tune`` trajectories (once the window is ``evidence_min_fill`` full), times a
   margin per joint: the smallest of ``MARGINS`` with no false WARN on the next ``--validate`` trajectories
   (the healthy maxima have heavy tails: the network's error depends on the scene as well as the pose), rounded
   up to 0.5 deg, 179 (off) when no margin is quiet;
3. on the other (held-out) trajectories runs the node's own :class:`~armpose_ros.monitor.FaultMonitor`
   (the evidence check alone: the blind thresholds and the step check off, they are the fault benchmark's):
   the false WARNs and ERRORs a healthy minute, and for every offset and joint, started at the beginning
   and at the middle of each trajectory (the offset there from the first frame), the probability of WARN
   within 1, 10 and 60 s, the median reported discrepancy as a fraction of the offset, and the alarms on
   the other joints (isolation).

Writes ``benchmarks/results/offset_recovery.{json,md,png}``.
Run: ``.venv/bin/python benchmarks/offset_recovery.py`` (20 + 20 + 20 trajectories of 95 s: about 40 minutes on 2
cores, most of it rendering; with the cache a rerun of the analysis takes about five).
"""
from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))
os.environ.setdefault("MUJOCO_GL", "egl")

from machine import cpu_name  # noqa: E402

from armpose_ros.monitor import FaultMonitor, Level, MonitorConfig  # noqa: E402
from armpose_ros.params import JOINTS, defaults  # noqa: E402

OFFSETS_DEG = (1.0, 2.0, 5.0, 10.0, 20.0, 45.0)
HORIZONS_S = (1.0, 10.0, 60.0)  # detection within
RESULTS = ROOT / "benchmarks" / "results"
CACHE = ROOT / "data" / "offset_recovery"


def scenario(k: int, seed: int, duration: float, rate: float):
    from offline.bags.scenario import load_scenario

    traj = ({"kind": "pick_and_place", "pause_s": 0.8, "speed_fraction": 0.25} if k % 2 == 0 else
            {"kind": "smooth", "speed_fraction": 0.2, "max_step_deg": 40})
    return load_scenario({"name": f"offset_recovery_{seed}_{k}", "duration": duration, "seed": seed * 1000 + k,
                          "rates": {"image": rate}, "trajectory": traj})


def offset_encoder(q, j: int, off: float, lower, upper) -> np.ndarray:
    """The true pose with ``off`` (rad) on joint j, the other way round where that would leave the joint's range."""
    enc = np.array(q, dtype=float)
    enc[j] += off if lower[j] <= q[j] + off <= upper[j] else -off
    return enc


def render_trajectory(k: int, seed: int, duration: float, rate: float, est, workers: int) -> dict:
    """One trajectory's frames through the estimator and the seeded fits (see the module doc)."""
    from offline.bags.scenario import make_motion, render_frames, sample_times

    sc = scenario(k, seed, duration, rate)
    motion = make_motion(sc)
    times = sample_times(sc.image_rate, sc.duration)
    q_true = motion.at(times)
    lo, hi = est.robot.lower, est.robot.upper
    n, dof, no = len(times), 6, len(OFFSETS_DEG)
    # beside the discrepancies, the seeded fits' sigma (rad) and robust costs, and the blind fit's cost: what an
    # evidence weighted by each frame's uncertainty, or a choice between hypotheses by cost, is worked out from
    out = {"t": times, "q": q_true, "q_blind": np.zeros((n, dof)), "conf": np.zeros((n, dof)),
           "d0": np.zeros((n, dof)), "d": np.zeros((n, no, dof, dof), np.float32), "signs": np.zeros((n, no, dof)),
           "sigma0": np.zeros((n, dof)), "sigma": np.zeros((n, no, dof, dof), np.float32),
           "cost_blind": np.zeros(n), "cost0": np.zeros(n), "cost": np.zeros((n, no, dof), np.float32)}
    est.reset()
    for i, rgb in render_frames(sc, motion, times, workers):
        e = est.estimate(rgb, stamp=float(times[i]))
        out["q_blind"][i], out["conf"][i], out["cost_blind"][i] = e.q, e.confidence, e.cost
        s0 = est.seeded(e, q_true[i])
        out["d0"][i], out["sigma0"][i], out["cost0"][i] = s0.discrepancy, s0.sigma, s0.cost
        for a, o in enumerate(OFFSETS_DEG):
            for j in range(dof):
                enc = offset_encoder(q_true[i], j, math.radians(o), lo, hi)
                out["signs"][i, a, j] = np.sign(enc[j] - q_true[i, j])
                s = est.seeded(e, enc)
                out["d"][i, a, j], out["sigma"][i, a, j], out["cost"][i, a, j] = s.discrepancy, s.sigma, s.cost
    return out


def load_or_render(k: int, a, est) -> dict:
    f = CACHE / f"traj_{a.seed}_{k}_{a.duration:g}s_{a.rate:g}hz_v2.npz"  # v2: with the fits' sigma and costs
    if f.is_file():
        return dict(np.load(f))
    t0 = time.time()
    d = render_trajectory(k, a.seed, a.duration, a.rate, est, a.workers)
    CACHE.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(f, **d)
    print(f"trajectory {k}: {len(d['t'])} frames in {time.time() - t0:.0f} s", flush=True)
    return d


def window_medians(t: np.ndarray, d: np.ndarray, h: float, fill: float) -> np.ndarray:
    """|median| of d (n,) over [t_k - h, t_k] at every frame whose window is ``fill`` full (NaN before)."""
    out = np.full(len(t), np.nan)
    lo = 0
    for k in range(len(t)):
        while t[lo] < t[k] - h:
            lo += 1
        if t[k] - t[0] >= fill * h:
            out[k] = abs(np.median(d[lo:k + 1]))
    return out


MARGINS = (1.1, 1.25, 1.5, 2.0, 3.0, 4.0)


def healthy_maxima(trajs: list[dict], cfg: dict) -> np.ndarray:
    """(2, 6): per window (short, long) and joint, the largest healthy window median (deg) over the trajectories."""
    worst = np.zeros((2, 6))
    for w, h in enumerate((cfg["evidence_short_s"], cfg["evidence_long_s"])):
        for tr in trajs:
            for j in range(6):
                m = window_medians(tr["t"], np.degrees(tr["d0"][:, j]), h, cfg["evidence_min_fill"])
                if np.isfinite(m).any():
                    worst[w, j] = max(worst[w, j], np.nanmax(m))
    return worst


def validate_margins(tune: list[dict], val: list[dict], cfg: dict) -> tuple[list, list, dict]:
    """Thresholds = the tuning trajectories' largest healthy window median x a margin per joint: the smallest of
    MARGINS with no false WARN on the validation trajectories (off, 179, when none has)."""
    worst = healthy_maxima(tune, cfg)
    chosen = [None] * 6
    for g in MARGINS:
        thr = np.minimum(179.0, np.maximum(1.0, np.ceil(2 * worst * g) / 2))
        mon = monitor_config(thr[0].tolist(), thr[1].tolist(), cfg)
        fw = sum(onsets(run_monitor(mon, tr, tr["d0"], 0, math.inf), Level.WARN) for tr in val)
        for j in range(6):
            if chosen[j] is None and fw[j] == 0:
                chosen[j] = g
    thr = [[179.0 if chosen[j] is None else float(min(179.0, max(1.0, math.ceil(2 * worst[w, j] * chosen[j]) / 2)))
            for j in range(6)] for w in range(2)]
    minutes = sum(float(tr["t"][-1] - tr["t"][0]) for tr in val) / 60.0
    return thr[0], thr[1], {"margins": {"short": chosen, "long": chosen}, "validation_min": round(minutes, 2),
                            "tune_min": round(sum(float(tr["t"][-1] - tr["t"][0]) for tr in tune) / 60.0, 2),
                            "healthy_max_deg": np.round(worst, 2).tolist()}


def monitor_config(short, long, cfg: dict) -> MonitorConfig:
    """The node's monitor with the evidence thresholds given and the other checks off (the evidence alone)."""
    # the absolute thresholds beyond any discrepancy (179 deg is not off: a wrist or shoulder twin reaches it)
    p = dict(cfg, warn_threshold_deg=[1000.0] * 6, error_threshold_deg=[2000.0] * 6,
             step_warn_threshold_deg=[180.0] * 6, step_error_threshold_deg=[180.0] * 6,
             evidence_short_warn_deg=list(short), evidence_long_warn_deg=list(long))
    return MonitorConfig.from_params(p)


def run_monitor(cfg: MonitorConfig, tr: dict, seeded: np.ndarray, start: int, length_s: float) -> np.ndarray:
    """Levels (frames, 6) of the monitor fed the trajectory from frame ``start`` for ``length_s`` seconds."""
    mon = FaultMonitor(cfg)
    t = tr["t"]
    stop = np.searchsorted(t, t[start] + length_s, side="left")
    levels = []
    for k in range(start, stop):
        reps = mon.update(t[k], tr["q_blind"][k], tr["conf"][k], tr["q"][k], seeded=seeded[k])
        levels.append([int(r.level) for r in reps])
    return np.array(levels).reshape(-1, 6)


def onsets(levels: np.ndarray, at_least: Level) -> np.ndarray:
    """Per joint, how many times the level rose to ``at_least`` or above."""
    up = levels >= int(at_least)
    return (up[1:] & ~up[:-1]).sum(0) + up[0]


def evaluate(trajs: list[dict], cfg: MonitorConfig, trial_s: float) -> dict:
    healthy_min = sum(float(tr["t"][-1] - tr["t"][0]) for tr in trajs) / 60.0
    fw, fe = np.zeros(6, int), np.zeros(6, int)
    for tr in trajs:
        lv = run_monitor(cfg, tr, tr["d0"], 0, math.inf)
        fw += onsets(lv, Level.WARN)
        fe += onsets(lv, Level.ERROR)
    # two trials a trajectory, the offset there from their first frame: from its start and ending with it
    trials = [(tr, s) for tr in trajs for s in sorted({0, int(np.searchsorted(tr["t"], tr["t"][-1] - trial_s))})]
    det = {}
    for a, o in enumerate(OFFSETS_DEG):
        first = np.full((len(trials), 6), np.inf)
        frac = []
        iso_warn = np.zeros(6, int)
        for n, (tr, s) in enumerate(trials):
            own = np.stack([tr["d"][:, a, j, j] for j in range(6)], 1).astype(float)  # each joint's own offset
            lv = run_monitor(cfg, tr, own, s, trial_s)
            t = tr["t"][s:s + len(lv)] - tr["t"][s]
            for j in range(6):
                hit = np.flatnonzero(lv[:, j] >= int(Level.WARN))
                if len(hit):
                    first[n, j] = t[hit[0]]
            frac.append(-(own[s:s + len(lv)] * tr["signs"][s:s + len(lv), a]) / math.radians(o))
            for j in range(6):  # isolation: the offset on joint j alone, alarms on the other joints
                lvj = run_monitor(cfg, tr, tr["d"][:, a, j].astype(float), s, trial_s)
                others = np.delete(lvj, j, axis=1)
                iso_warn[j] += int((others >= int(Level.WARN)).any(0).sum())
        frac = np.concatenate(frac)
        det[f"{o:g}"] = {"p_warn_within": {f"{h:g}": (first <= h).mean(0).round(3).tolist() for h in HORIZONS_S},
                         "median_discrepancy_fraction": np.median(frac, 0).round(3).tolist(),
                         "other_joints_warned": iso_warn.tolist(), "trials": len(trials)}
    return {"healthy_min": round(healthy_min, 2), "false_warn": fw.tolist(), "false_error": fe.tolist(),
            "false_warn_per_10min": (fw.sum() / healthy_min * 10).round(3).item(), "detection": det}


def smallest(det: dict, horizon: str, p: float = 0.95) -> list[float | None]:
    """Per joint, the smallest offset (deg) detected with probability >= p within ``horizon`` s."""
    out = []
    for j in range(6):
        ok = [float(o) for o, d in det.items() if d["p_warn_within"][horizon][j] >= p]
        out.append(min(ok) if ok else None)
    return out


def markdown(r: dict) -> str:
    ev, names = r["test"], [j.replace("joint_", "") for j in JOINTS]
    f = lambda v: "-" if v is None else f"{v:g}"  # noqa: E731
    lines = ["# Offset recovery", "",
             f"{r['date']}, {r['cpu']}, shipped model, commit {r['commit']}. `python benchmarks/offset_recovery.py "
             f"{r['args']}`.", "",
             f"{r['n_tune']} trajectories ({r['tune_min']:.1f} min) set the evidence thresholds' scale, "
             f"{r.get('n_validate', 0)} more their margins, {r['n_test']} "
             f"others ({ev['healthy_min']:.1f} min) are scored; {r['duration_s']:g} s each at {r['rate']:g} Hz, "
             "pick-and-place cycles and smooth work-cell motion, one randomized scene each. The offset is present "
             f"from the first frame of a {r['trial_s']:g} s trial (two a trajectory: from its start and ending with "
             "it); the evidence check alone (blind thresholds and step check off).", "",
             "## The smallest offset found with probability >= 0.95", "",
             "| within | " + " | ".join(names) + " |", "|---|" + "---:|" * 6]
    for h in ("10", "60"):
        lines.append(f"| {h} s | " + " | ".join(f(v) for v in smallest(ev["detection"], h)) + " |")
    lines += ["", f"Goal within 60 s: 3 / 3 / 3 / 8 / 8 / 15 deg. False WARNs on the held-out healthy replay: "
              f"{sum(ev['false_warn'])} in {ev['healthy_min']:.1f} min ({ev['false_warn_per_10min']:.2f} per 10 min; "
              f"criterion at most 1), false ERRORs: {sum(ev['false_error'])} (criterion 0); per joint "
              f"{ev['false_warn']}.", "",
             "## Thresholds (deg; the node's `evidence_*_warn_deg`)", "",
             "| window | " + " | ".join(names) + " |", "|---|" + "---:|" * 6,
             f"| short {r['config']['evidence_short_s']:g} s | " + " | ".join(f"{v:g}" for v in r["short_warn_deg"])
             + " |",
             f"| long {r['config']['evidence_long_s']:g} s | " + " | ".join(f"{v:g}" for v in r["long_warn_deg"])
             + " |", "", _margins_line(r), "",
             "## Detection by offset", "",
             "| offset | within | " + " | ".join(names) + " |", "|---|---|" + "---:|" * 6]
    for o, d in ev["detection"].items():
        for h in ("1", "10", "60"):
            lines.append(f"| {o} deg | {h} s | " + " | ".join(f"{v:.2f}" for v in d["p_warn_within"][h]) + " |")
    lines += ["", "Median reported discrepancy as a fraction of the offset, and WARNs raised on the other joints "
              "(isolation: trials x joints):", "", "| offset | " + " | ".join(names) + " | other joints warned |",
              "|---|" + "---:|" * 7]
    for o, d in ev["detection"].items():
        lines.append(f"| {o} deg | " + " | ".join(f"{v:.2f}" for v in d["median_discrepancy_fraction"])
                     + f" | {d['other_joints_warned']} of {d['trials']} x 5 |")
    lines += ["", "![detection](offset_recovery.png)", ""]
    return "\n".join(lines)


def _margins_line(r: dict) -> str:
    tu = r["tuning"]
    return (f"Each threshold is the tuning set's largest healthy window median times a margin per joint, the "
            f"smallest of {list(MARGINS)} with no false WARN on {r['n_validate']} validation trajectories "
            f"({tu['validation_min']:.1f} min; none: off): {tu['margins']['short']}.")


def plot(r: dict, png: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    det = r["test"]["detection"]
    offs = [float(o) for o in det]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, h in zip(axes, ("10", "60"), strict=True):
        for j, name in enumerate(JOINTS):
            ax.plot(offs, [det[o]["p_warn_within"][h][j] for o in det], marker="o", label=name)
        ax.axhline(0.95, color="grey", lw=0.8, ls="--")
        ax.set_xscale("log")
        ax.set_xlabel("encoder offset (deg), present from the first frame")
        ax.set_title(f"WARN within {h} s")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("detection probability")
    axes[1].legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    fig.savefig(png, dpi=100)
    plt.close(fig)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--tune", type=int, default=20, help="trajectories whose healthy maxima the thresholds scale")
    ap.add_argument("--validate", type=int, default=20,
                    help="trajectories that choose each joint's margin over the tuning maxima")
    ap.add_argument("--test", type=int, default=20, help="held-out trajectories that are scored")
    ap.add_argument("--duration", type=float, default=95.0, help="seconds per trajectory")
    ap.add_argument("--rate", type=float, default=10.0, help="camera frames a second")
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--workers", type=int, default=2, help="render processes")
    ap.add_argument("--out", type=Path, default=RESULTS)
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                    help="a node parameter other than its default, e.g. evidence_min_fill=0.6 (the analysis of the "
                         "cached trajectories is rerun in minutes)")
    a = ap.parse_args(argv)
    import yaml

    cfg = defaults()
    for kv in a.set:  # before minutes of rendering: a typo fails at once
        name, _, value = kv.partition("=")
        if name not in cfg:
            sys.exit(f"--set {kv}: the node has no parameter {name!r}")
        cfg[name] = yaml.safe_load(value)
    from armpose_ros.estimator import Estimator
    from armpose_ros.paths import data_file

    est = Estimator.load(data_file("models", "kr6r900sixx.onnx"), threads=1)
    trajs = [load_or_render(k, a, est) for k in range(a.tune + a.validate + a.test)]
    trial_s = max(HORIZONS_S)
    if a.duration < trial_s:
        sys.exit(f"--duration {a.duration}: a trial needs {trial_s:g} s")
    if a.tune < 1 or a.validate < 1:
        sys.exit("--tune and --validate need at least one trajectory each")
    short, long, tuning = validate_margins(trajs[:a.tune], trajs[a.tune:a.tune + a.validate], cfg)
    res = {"date": time.strftime("%Y-%m-%d", time.gmtime()), "cpu": cpu_name(), "commit": _commit(),
           "args": " ".join(argv if argv is not None else sys.argv[1:]), "n_tune": a.tune, "n_validate": a.validate,
           "n_test": a.test,
           "duration_s": a.duration, "rate": a.rate, "tuning": tuning, "trial_s": trial_s,
           "tune_min": round(sum(float(t["t"][-1] - t["t"][0]) for t in trajs[:a.tune]) / 60, 2),
           "config": {k: cfg[k] for k in ("evidence_short_s", "evidence_long_s", "evidence_error_factor",
                                          "evidence_min_fill", "clear_fraction")},
           "short_warn_deg": short, "long_warn_deg": long}
    res["test"] = evaluate(trajs[a.tune + a.validate:], monitor_config(short, long, cfg), trial_s)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "offset_recovery.json").write_text(json.dumps(res, indent=1) + "\n")
    (a.out / "offset_recovery.md").write_text(markdown(res))
    plot(res, a.out / "offset_recovery.png")
    print(markdown(res))
    return 0


def _commit() -> str:
    import subprocess

    r = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True)
    return r.stdout.strip() or "unknown"


if __name__ == "__main__":
    sys.exit(main())
