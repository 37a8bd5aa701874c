"""Offline: the fault monitor (absolute + step checks) on the cached per-frame estimates of fault bags,
scored as benchmarks/fault_detection.py scores the node.

    python reports/runs/2026-12-13_step/render_bags.py 2 data/fd_dev      # seed 2: 13 bags, estimates cached
    python reports/runs/2026-12-13_step/tune_step.py data/fd_dev '{}' '{"step_hold_s": 2.0}'

Each JSON argument overrides fields of the node's MonitorConfig (config/estimator.yaml).
"""
import json
import sys
import time
from dataclasses import replace
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))

from armpose_ros.estimator import Estimator  # noqa: E402
from armpose_ros.score import summarize  # noqa: E402
from training.tune_monitor import Recording, base_config, estimate_bag, node_params  # noqa: E402

MODEL = ROOT / "models" / "kr6r900sixx.onnx"


def recordings(work: Path) -> list[Recording]:
    twins = Estimator.load(MODEL, threads=1).robot.image_twins
    return [Recording(bag, estimate_bag(bag, MODEL, work / "estimates"), twins)
            for bag in sorted((work / "bags").iterdir()) if (work / "estimates" / f"{bag.name}.npz").is_file()]


def evaluate(recs: list[Recording], **overrides) -> dict:
    cfg = replace(base_config(node_params()), **overrides)
    s = summarize([r.score(r.levels(cfg), cfg) for r in recs])
    fa, c = s["false_alarms"], s["criteria"]
    per_joint: dict = {}
    for a in fa["list"]:
        n = per_joint.setdefault(a["joint"], [0, 0])
        n[0] += 1
        n[1] += a["level"] == "ERROR"
    off = c["offsets_detected_within_1s"]
    return {"healthy_min": round(s["healthy_min"], 1), "false_alarms": fa["warn_or_error"],
            "per_min": fa["warn_or_error_per_minute"], "false_errors": fa["error"],
            "error_time_healthy_s": fa["error_time_on_healthy_s"], "per_joint": per_joint,
            "offsets_in_time": f"{off['detected_in_time']}/{off['required']}",
            "detected": {k: f"{v['detected']}/{v['count']}" for k, v in s["faults_by_kind"].items()},
            "missed": off.get("missed", [])}


def main() -> None:
    work = Path(sys.argv[1])
    recs = recordings(work)
    for spec in sys.argv[2:]:
        kw = {k: tuple(v) if isinstance(v, list) else v for k, v in json.loads(spec).items()}
        t = time.time()
        print(spec, "->", json.dumps(evaluate(recs, **kw)), f"({time.time() - t:.0f} s)", flush=True)


if __name__ == "__main__":
    main()
