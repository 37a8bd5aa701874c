"""Fault-monitor thresholds from healthy operation, chosen by how often they would alarm over time.

Per-frame error percentiles (``offline.evaluation.evaluate.suggest_thresholds``) do not say how often the
monitor alarms: the estimator's errors come in runs of seconds (the same pose gives the same
error), so a threshold that only 1 % of independent frames exceed is still exceeded for the whole
persistence time several times a minute.  This tool runs recordings of a *healthy* arm (scenario
bags: images, encoders, ground truth) through the estimator offline, runs the fault monitor on the
estimates for a grid of thresholds, counts the alarm episodes that would start on the healthy
stretches (as ``offline.bags.score`` counts them), and picks per joint

* **WARN**: the smallest threshold (at least ``--floor``) whose false WARN-or-worse alarms stay within
  ``--warn-budget`` per healthy minute (per joint);
* **ERROR**: the smallest threshold above WARN with no false ERROR on the tuning bags, times
  ``--error-margin`` (the tuning bags are a sample: a little headroom), at most 180 deg.

    python -m offline.bags.tune_monitor --make-bags 10       # render 10 healthy bags (about 19 min of motion)
    python -m offline.bags.tune_monitor                      # -> reports/monitor_tuning.{md,json}

The bags are the long fault-detection run's plan for another seed (``--plan-seed``, 1; the run
itself uses 0) with the faults removed, the occluded-wrist events kept.  Per-frame estimates are
cached beside them (``<work>/estimates``).  Everything else (persistence, hysteresis, minimum
confidence, the image twins) is the node's configuration, so the thresholds fit the monitor as it
runs.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from armpose_ros.kinematics import wrap_angle
from armpose_ros.monitor import (
    STEP_OFF,
    Check,
    FaultMonitor,
    Level,
    MonitorConfig,
    RaisedBy,
    _Joint,
    combined,
    nearest_twin,
)
from armpose_ros.paths import SOURCE_ROOT
from armpose_ros.sync import encoder_jumps
from offline.bags.score import DiagSeries, load_ground_truth, read_joint_states, score_series

ROOT = SOURCE_ROOT
WORK = ROOT / "data" / "monitor_tuning"
GRID = np.array(list(range(1, 21)) + list(range(22, 41, 2)) + list(range(45, 91, 5)) + list(range(100, 181, 10)),
                float)
ENCODER_TIMEOUT_S = 1.0  # the node's encoder_timeout_s: no joint_states this long -> STALE
WHY_CHECK = {"unchecked": Check.LOW_CONFIDENCE.value, "stale": Check.STALE.value, "no_encoder": Check.NO_ENCODER.value}


def make_bags(n: int, plan_seed: int, work: Path, workers: int = 2) -> list[Path]:
    """``n`` healthy bags: the fault-detection plan for ``plan_seed`` without its faults."""
    from offline.bags.scenario import build_bag, load_scenario, plan

    out = []
    for d in plan(plan_seed, 20, 10.0, 120.0)[:n]:
        d = dict(d, faults=[], name=d["name"].replace("fd_", "tune_"))
        bag = work / "bags" / d["name"]
        if not (bag / "metadata.yaml").is_file():
            build_bag(load_scenario(d), bag, workers=workers, progress=False)
            print(f"rendered {bag} ({d['duration']:.0f} s)", flush=True)
        out.append(bag)
    return out


_ESTIMATORS: dict = {}


def estimate_bag(bag: Path, model: Path, cache: Path, threads: int = 2) -> dict:
    """Per-frame estimates of a bag's images, as the node makes them (tracking on); cached."""
    from offline.bags.bagrun import model_fingerprint

    f = cache / f"{bag.name}.npz"
    sha = model_fingerprint(model)  # the same path may hold another model since (a new one shipped)
    if f.is_file():
        d = np.load(f)
        if str(d["model"]) == str(model) and "model_sha256" in d.files and str(d["model_sha256"]) == sha:
            return {k: d[k] for k in ("stamp", "q", "confidence")}
    from armpose_ros.estimator import Estimator
    from armpose_ros.image_decode import decode_msg
    from armpose_ros.replay import Bag, typestore

    key = (str(model), threads)
    if key not in _ESTIMATORS:
        _ESTIMATORS[key] = Estimator.load(model, threads=threads)
    est = _ESTIMATORS[key]
    est.reset()  # tracking starts afresh in every bag, as a node started for it
    ts = typestore()
    topic = load_ground_truth(bag)["topics"]["image"]
    S, Q, C = [], [], []
    for m in Bag(bag).messages([topic]):
        msg = ts.deserialize_cdr(m.data, m.msgtype)
        e = est.estimate(decode_msg(msg, expected_size=est.image_size))
        S.append(msg.header.stamp.sec + msg.header.stamp.nanosec * 1e-9)
        Q.append(e.q)
        C.append(e.confidence)
    out = {"stamp": np.array(S), "q": np.array(Q), "confidence": np.array(C)}
    cache.mkdir(parents=True, exist_ok=True)
    np.savez(f, model=str(model), model_sha256=sha, **out)
    return out


def encoder_at(t_enc: np.ndarray, q_enc: np.ndarray, s: float, tol: float = 0.05) -> np.ndarray | None:
    """The encoder positions at image stamp ``s`` from samples within ``tol`` (NaN for a joint without any),
    None without any sample (as the node's EncoderBuffer)."""
    lo, hi = np.searchsorted(t_enc, s - tol), np.searchsorted(t_enc, s + tol, side="right")
    if lo >= hi:
        return None
    T, Q = t_enc[lo:hi], q_enc[lo:hi]
    out = np.full(Q.shape[1], np.nan)
    for j in range(Q.shape[1]):
        ok = np.isfinite(Q[:, j])
        if ok.any():
            out[j] = np.interp(s, T[ok], Q[ok, j])
    return out


class Recording:
    """One bag's ground truth, encoder stream and per-frame estimates, with what the monitor compares."""

    def __init__(self, bag: Path, est: dict, equivalent):
        self.name = bag.name
        self.gt = load_ground_truth(bag)
        topics = self.gt["topics"]
        self.truth = read_joint_states(bag, topics["ground_truth"])
        self.enc = read_joint_states(bag, topics["joint_states"])
        self.stamp, self.q, self.conf = est["stamp"], est["q"], est["confidence"]
        t_enc, q_enc = self.enc
        n, dof = self.q.shape
        self.encoder = np.full((n, dof), np.nan)
        self.stale = np.zeros(n, bool)
        for k, s in enumerate(self.stamp):
            e = encoder_at(t_enc, q_enc, s)
            if e is not None:
                self.encoder[k] = e
            last = np.searchsorted(t_enc, s, side="right") - 1
            self.stale[k] = last < 0 or s - t_enc[last] > ENCODER_TIMEOUT_S
        # the twin nearest the encoder and the discrepancy: independent of the thresholds
        self.est = np.empty_like(self.q)
        self.disc = np.empty_like(self.q)
        for k in range(n):
            self.est[k], self.disc[k] = nearest_twin(self.q[k], self.encoder[k], equivalent)
        self.signed = wrap_angle(self.est - self.encoder)  # what the step check looks at
        # the encoder's jumps between frames on its 100 Hz stream, as the node measures them (EncoderBuffer.jumps)
        self.jump = np.zeros((n, dof))
        for k, s in enumerate(self.stamp):
            t0 = float(self.stamp[k - 1]) if k and self.stamp[k - 1] < s else s - 0.1
            self.jump[k] = encoder_jumps(t_enc, q_enc, t0, s)

    def levels(self, cfg: MonitorConfig) -> np.ndarray:
        """(n, dof) levels the monitor reports, joint by joint (the FaultMonitor's own rules, ``_Joint.judge``; the
        twin choice is made once above).  ``tune_monitor`` checks this against the FaultMonitor itself."""
        return self.statuses(cfg)[0]

    def statuses(self, cfg: MonitorConfig) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(levels, check, raised_by), each (n, dof): what the node's joint statuses would carry (``level``, the
        ``check`` and ``raised by`` keys)."""
        n, dof = self.q.shape
        check = np.full((n, dof), Check.STALE.value, object)
        raised = np.full((n, dof), RaisedBy.NONE.value, object)
        warn_ok = cfg.checkable(self.conf, np.asarray(cfg.warn_deg)[None])
        error_ok = cfg.checkable(self.conf, np.asarray(cfg.error_deg)[None])
        warn, error = np.radians(cfg.warn_deg), np.radians(cfg.error_deg)
        off = (STEP_OFF,) * dof
        s_warn, s_error = np.radians(cfg.step_warn_deg or off), np.radians(cfg.step_error_deg or off)
        out = np.zeros((n, dof), int)
        start = float(self.stamp[0])
        for j in range(dof):
            st = _Joint()
            for k in range(n):
                t = float(self.stamp[k])
                has_enc = bool(np.isfinite(self.encoder[k, j]))
                lvl, why = st.judge(t, self.disc[k, j], warn_ok[k, j], error_ok[k, j], has_enc, start, warn[j],
                                    error[j], cfg)
                step = st.judge_step(t, self.signed[k, j], self.encoder[k, j], self.conf[k, j], has_enc, s_warn[j],
                                     s_error[j], cfg, self.jump[k, j], lvl in (Level.WARN, Level.ERROR))
                out[k, j] = int(combined(lvl, step))
                check[k, j] = WHY_CHECK[why] if why != "checked" else (
                    Check.WARN_AND_ERROR.value if warn_ok[k, j] else Check.ERROR_ONLY.value)
                if combined(lvl, step) != lvl:
                    raised[k, j] = (RaisedBy.ENCODER_JUMP if st.step.alone else RaisedBy.STEP).value
                elif lvl in (Level.WARN, Level.ERROR):
                    raised[k, j] = RaisedBy.CAMERA.value
        out[self.stale] = int(Level.STALE)
        check[self.stale], raised[self.stale] = Check.STALE.value, RaisedBy.NONE.value
        return out, check, raised

    def score(self, cfg: MonitorConfig):
        n = len(self.stamp)
        levels, check, raised = self.statuses(cfg)
        ds = DiagSeries(self.stamp + 0.02, levels, [[""] * levels.shape[1]] * n, self.conf, np.degrees(self.disc),
                        self.stamp.copy(), np.asarray(cfg.warn_deg, float), np.asarray(cfg.error_deg, float),
                        np.zeros(n, int), [""] * n, check, raised)
        return score_series(self.gt, self.truth, self.enc, (self.stamp, self.q), ds, name=self.name, plots=False)


def false_alarm_curves(recs: list[Recording], base: MonitorConfig, grid=GRID) -> dict:
    """Per threshold T (all joints at T) and joint: false WARN-or-worse and ERROR alarm onsets on the healthy
    stretches, and the healthy minutes."""
    dof = len(base.joint_names)
    fa_w, fa_e = np.zeros((len(grid), dof)), np.zeros((len(grid), dof))
    healthy = 0.0
    for g, T in enumerate(grid):
        cfg = replace(base, warn_deg=(float(T),) * dof, error_deg=(float(T) + 1e-6,) * dof)
        healthy = 0.0
        for r in recs:
            sc = r.score(cfg)
            healthy += sc.healthy_s / 60.0
            for a in sc.false_alarms:
                j = base.joint_names.index(a["joint"])
                fa_w[g, j] += 1
                fa_e[g, j] += a["level"] == "ERROR"
    return {"grid_deg": grid.tolist(), "false_warn": fa_w.tolist(), "false_error": fa_e.tolist(),
            "healthy_min": healthy}


def choose(curves: dict, floor_deg, warn_budget: float, error_margin: float) -> tuple[list[float], list[float]]:
    grid = np.asarray(curves["grid_deg"])
    fa_w, fa_e = np.asarray(curves["false_warn"]), np.asarray(curves["false_error"])
    rate_w = fa_w / max(curves["healthy_min"], 1e-9)
    warn, error = [], []
    for j in range(fa_w.shape[1]):
        ok = (grid >= floor_deg[j]) & (rate_w[:, j] <= warn_budget)
        ok &= np.flip(np.cumprod(np.flip(ok)).astype(bool))  # and every larger threshold too
        w = float(grid[ok][0]) if ok.any() else 90.0
        ok_e = (grid > w) & (fa_e[:, j] == 0)
        ok_e &= np.flip(np.cumprod(np.flip(ok_e)).astype(bool))
        e = float(grid[ok_e][0]) if ok_e.any() else 180.0
        w = min(w, 179.0)  # 179 / 180: never raised (a wrapped discrepancy is at most 180)
        warn.append(w)
        error.append(float(min(180.0, max(w + 1.0, np.ceil(e * error_margin)))))
    return warn, error


def check_against_monitor(rec: Recording, cfg: MonitorConfig, equivalent) -> None:
    """The fast joint-by-joint replay must give the FaultMonitor's own levels."""
    mon = FaultMonitor(cfg, equivalent=equivalent)
    ref = np.array([[int(x.level) for x in mon.update(s, q, c, None if np.isnan(e).all() else e, jmp)]
                    for s, q, c, e, jmp in zip(rec.stamp, rec.q, rec.conf, rec.encoder, rec.jump, strict=True)])
    ref[rec.stale] = int(Level.STALE)
    fast = rec.levels(cfg)
    if not np.array_equal(ref, fast):
        k = np.argwhere(ref != fast)[0]
        raise AssertionError(f"joint-by-joint replay differs from the FaultMonitor at frame {k[0]} joint {k[1]}")


def check_summary(recs: list[Recording], cfg: MonitorConfig) -> dict:
    """The fault-detection score (``offline.bags.score.summarize``) of bags with faults under ``cfg``, briefly."""
    from offline.bags.score import summarize

    s = summarize([r.score(cfg) for r in recs])
    fa, c = s["false_alarms"], s["criteria"]
    return {"warn_deg": list(cfg.warn_deg), "error_deg": list(cfg.error_deg), "healthy_min": s["healthy_min"],
            "false_alarms": fa["warn_or_error"], "false_alarms_per_min": fa["warn_or_error_per_minute"],
            "false_errors": fa["error"], "offsets_required": c["offsets_detected_within_1s"]["required"],
            "offsets_in_time": c["offsets_detected_within_1s"]["detected_in_time"],
            "detected": {k: f"{v['detected']}/{v['count']}" for k, v in s["faults_by_kind"].items()},
            "criteria": {k: bool(v["pass"]) for k, v in c.items()}}


def base_config(params: dict) -> MonitorConfig:
    return MonitorConfig.from_params(params)


def node_params() -> dict:
    """The node's shipped settings (armpose_ros.params; config/estimator.yaml holds the same, by test)."""
    from armpose_ros.params import defaults

    return defaults()


def markdown(r: dict) -> str:
    names = r["joint_names"]
    lines = ["# Fault-monitor thresholds from healthy bags", "",
             f"{len(r['bags'])} healthy bags ({', '.join(r['bags'])}), {r['healthy_min']:.1f} healthy minutes, "
             f"{r['frames']} frames, model `{Path(r['model']).name}`; the node's monitor settings (persistence "
             f"{r['persistence_s']} s, clear {r['clear_fraction']} x threshold for {r['clear_time_s']} s, min "
             f"confidence {r['min_confidence']}). Rule: {r['rule']}", "",
             "| | " + " | ".join(names) + " |", "|---|" + "---:|" * len(names),
             "| WARN (deg) | " + " | ".join(f"{v:.0f}" for v in r["warn_threshold_deg"]) + " |",
             "| ERROR (deg) | " + " | ".join(f"{v:.0f}" for v in r["error_threshold_deg"]) + " |",
             "| false WARN-or-worse a minute at WARN | "
             + " | ".join("–" if v is None else f"{v:.2f}" for v in r["false_warn_per_min_at_warn"]) + " |",
             "", "179 / 180: never raised (no threshold below 180 deg kept this joint quiet).", "",
             "False alarm onsets per healthy minute against the threshold (all joints at it):", "",
             "| threshold (deg) | " + " | ".join(names) + " |", "|---:|" + "---:|" * len(names)]
    c = r["curves"]
    for g, T in enumerate(c["grid_deg"]):
        if T <= 30 or T % 10 == 0:
            lines.append(f"| {T:.0f} | " + " | ".join(f"{v / c['healthy_min']:.2f}" for v in c["false_warn"][g]) + " |")
    ch = r.get("check")
    if ch:
        lines += ["", f"## Offline check on bags with faults ({len(ch['bags'])} bags: {ch['bags'][0]} ...)", "",
                  "The same replay (estimates made once, the monitor run on them as the node runs it) scored as "
                  "`benchmarks/fault_detection.py` scores the node:", "",
                  "| thresholds | WARN (deg) | ERROR (deg) | false alarms (per min) | false ERROR | offsets within "
                  "1 s | detected |", "|---|---|---|---|---:|---|---|"]
        for name in ("shipped", "tuned"):
            x = ch[name]
            lines.append(f"| {name} | {_list(x['warn_deg'])} | {_list(x['error_deg'])} | {x['false_alarms']} "
                         f"({x['false_alarms_per_min']:.2f}) | {x['false_errors']} | {x['offsets_in_time']} of "
                         f"{x['offsets_required']} | " + ", ".join(f"{k} {v}" for k, v in x["detected"].items()) + " |")
    lines += ["", "Reproduce: `python -m offline.bags.tune_monitor --make-bags 10 --check data/fault_detection/bags/*` "
              "(see its docstring).", ""]
    return "\n".join(lines)


def _list(v) -> str:
    return " / ".join(f"{x:.0f}" for x in v)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("bags", nargs="*", type=Path, help="healthy scenario bags (default: <work>/bags/*)")
    ap.add_argument("--make-bags", type=int, default=0, help="render this many healthy bags first")
    ap.add_argument("--plan-seed", type=int, default=1)
    ap.add_argument("--work", type=Path, default=WORK)
    ap.add_argument("--model", type=Path, default=None, help="ONNX model (default: the shipped one)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--warn-budget", type=float, default=0.1, help="false WARN-or-worse alarms per minute, per joint")
    ap.add_argument("--error-margin", type=float, default=1.25)
    ap.add_argument("--floor", type=float, nargs=6, default=(2.0, 2.0, 2.0, 3.0, 3.0, 5.0))
    ap.add_argument("--check", nargs="+", type=Path, default=None,
                    help="bags with faults (images kept, e.g. data/fault_detection/bags/*): scored offline with the "
                         "shipped and the tuned thresholds")
    ap.add_argument("--out", type=Path, default=ROOT / "reports")
    a = ap.parse_args(argv)
    from armpose_ros.metadata import ModelMetadata
    from armpose_ros.paths import data_file

    model = (a.model or Path(data_file("models", "kr6r900sixx.onnx"))).resolve()
    if a.make_bags:
        make_bags(a.make_bags, a.plan_seed, a.work)
    bags = a.bags or sorted(p for p in (a.work / "bags").glob("*") if (p / "metadata.yaml").is_file())
    if not bags:
        sys.exit(f"no bags: pass some, or --make-bags N (into {a.work / 'bags'})")
    robot = ModelMetadata.load(model.with_suffix(".json")).robot
    t0 = time.time()
    recs = [Recording(b, estimate_bag(b, model, a.work / "estimates", a.threads), robot.image_twins) for b in bags]
    params = node_params()
    base = base_config(params)
    check_against_monitor(recs[0], base, robot.image_twins)
    curves = false_alarm_curves(recs, base)
    warn, error = choose(curves, a.floor, a.warn_budget, a.error_margin)
    grid = np.asarray(curves["grid_deg"])
    at_warn = [float(np.asarray(curves["false_warn"])[np.searchsorted(grid, w), j] / curves["healthy_min"])
               if w in grid else None for j, w in enumerate(warn)]
    r = {"bags": [b.name for b in bags], "model": str(model), "joint_names": list(base.joint_names),
         "frames": int(sum(len(x.stamp) for x in recs)), "healthy_min": curves["healthy_min"],
         "persistence_s": base.persistence_s, "clear_fraction": base.clear_fraction, "clear_time_s": base.clear_time_s,
         "min_confidence": base.min_confidence,
         "rule": f"WARN = the smallest threshold >= {list(a.floor)} deg from which on every threshold gives at most "
                 f"{a.warn_budget} false WARN-or-worse alarms per healthy minute on that joint; ERROR = "
                 f"{a.error_margin} x the smallest above WARN from which on no false ERROR occurs (at most 180)",
         "warn_threshold_deg": warn, "error_threshold_deg": error, "false_warn_per_min_at_warn": at_warn,
         "curves": curves}
    if a.check:
        checks = [Recording(b, estimate_bag(b, model, a.work / "estimates", a.threads), robot.image_twins)
                  for b in a.check]
        r["check"] = {"bags": [b.name for b in a.check], "shipped": check_summary(checks, base),
                      "tuned": check_summary(checks, replace(base, warn_deg=tuple(warn), error_deg=tuple(error)))}
    r["seconds"] = round(time.time() - t0, 1)
    a.out.mkdir(parents=True, exist_ok=True)
    (a.out / "monitor_tuning.json").write_text(json.dumps(r, indent=1) + "\n")
    (a.out / "monitor_tuning.md").write_text(markdown(r))
    print(markdown(r))
    return 0


if __name__ == "__main__":
    sys.exit(main())
