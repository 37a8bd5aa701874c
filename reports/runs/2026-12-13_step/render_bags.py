"""Render a fault-detection plan's bags (images kept) and cache the estimator's per-frame estimates.

    python reports/runs/2026-12-13_step/render_bags.py SEED WORK [noest]
"""
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[3]
sys.path.insert(0, str(ROOT))

from training.scenario import build_bag, load_scenario, plan  # noqa: E402
from training.tune_monitor import estimate_bag  # noqa: E402


def main() -> None:
    seed, work = int(sys.argv[1]), Path(sys.argv[2])
    estimate = len(sys.argv) < 4 or sys.argv[3] != "noest"
    model = ROOT / "models" / "kr6r900sixx.onnx"
    for d in plan(seed, 20, 10.0, 120.0):
        sc = load_scenario(d)
        bag = work / "bags" / sc.name
        t = time.time()
        if not (bag / "metadata.yaml").is_file():
            build_bag(sc, bag, workers=2, progress=False)
        t1 = time.time()
        if estimate:
            estimate_bag(bag, model, work / "estimates")
        print(f"{sc.name} {sc.duration:.0f} s: rendered in {t1 - t:.0f} s, estimated in {time.time() - t1:.0f} s",
              flush=True)


if __name__ == "__main__":  # the renderer's worker processes are spawned
    main()
