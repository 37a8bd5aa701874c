"""Offline: the step check with the encoder's jumps measured on the processed frames ("frame") or on its 100 Hz
stream ("full", as the node does since session 12), on the cached per-frame estimates of fault bags with frames
dropped at random, as the node drops them while busy; scored as benchmarks/fault_detection.py scores the node.

    python reports/runs/2026-12-13_step/frame_drops.py data/fd_dev 0.87 frame
    python reports/runs/2026-12-13_step/frame_drops.py data/fd_dev 0.87 full '{}' '{"step_jump_warn": false}'

(0.87: the share of frames kept.)  Each JSON argument overrides fields of the node's MonitorConfig.
"""
import json
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))

from armpose_ros.estimator import Estimator  # noqa: E402
from armpose_ros.score import summarize  # noqa: E402
from training.tune_monitor import Recording, base_config, estimate_bag, node_params  # noqa: E402

MODEL = ROOT / "models" / "kr6r900sixx.onnx"


def recordings(work: Path, keep: float, mode: str) -> list[Recording]:
    twins = Estimator.load(MODEL, threads=1).robot.image_twins
    rng = np.random.default_rng(0)
    out = []
    for bag in sorted((work / "bags").iterdir()):
        if not (work / "estimates" / f"{bag.name}.npz").is_file():
            continue
        est = dict(estimate_bag(bag, MODEL, work / "estimates"))
        n = len(est["stamp"])
        sel = rng.uniform(size=n) < keep
        est = {k: (v[sel] if hasattr(v, "shape") and v.shape[:1] == (n,) else v) for k, v in est.items()}
        r = Recording(bag, est, twins)
        if mode == "frame":  # no full-rate jumps: the step check measures them on the frames' encoder values
            r.jump = np.full(r.jump.shape, None, dtype=object)
        out.append(r)
    return out


def main() -> None:
    work, keep, mode = Path(sys.argv[1]), float(sys.argv[2]), sys.argv[3]
    recs = recordings(work, keep, mode)
    for spec in sys.argv[4:] or ["{}"]:
        kw = {k: tuple(v) if isinstance(v, list) else v for k, v in json.loads(spec).items()}
        cfg = replace(base_config(node_params()), **kw)
        s = summarize([r.score(r.levels(cfg), cfg) for r in recs])
        fa, off = s["false_alarms"], s["criteria"]["offsets_detected_within_1s"]
        per = {}
        for a in fa["list"]:
            per[a["joint"]] = per.get(a["joint"], 0) + 1
        kinds = {k: f"{v['detected']}/{v['count']}" for k, v in s["faults_by_kind"].items()}
        print(f"{mode} {keep} {spec}: healthy {s['healthy_min']:.1f} min, false alarms {fa['warn_or_error']} "
              f"({fa['warn_or_error_per_minute']:.2f}/min, ERROR {fa['error']}) {per}; offsets in 1 s "
              f"{off['detected_in_time']}/{off['required']}; by kind {kinds}")
        if off.get("missed"):
            print("  missed:", off["missed"])


if __name__ == "__main__":
    main()
