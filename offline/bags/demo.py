"""``make demo``: the bundled demo scenario replayed through the estimator with the shipped model.

    python -m offline.bags.demo                      # what make demo runs
    python -m offline.bags.demo --estimator oracle   # the same harness with the ground-truth test double

1. the demo bag (``config/scenarios/demo.yaml``: 32 s of a pick-and-place cycle, an occluded
   wrist, one encoder fault of each kind) is rendered into ``data/bags/demo`` unless it is there
   already (for the same scenario);
2. the estimator node starts in this process with the shipped model
   (``models/kr6r900sixx.onnx``), on a private ROS domain;
3. the bag is replayed at its recorded rate (raw CDR), while a live table shows per joint the
   encoder, the estimate, the discrepancy and the level the node reports on /diagnostics;
4. the node's outputs are recorded and scored against the ground truth; the score is printed
   and the report written to ``data/demo/report/report.md`` (with PNG plots).
"""
from __future__ import annotations

import argparse
import os
import random
import shutil
import sys
import threading
import time
from pathlib import Path

from armpose_ros.monitor import Level
from armpose_ros.paths import SOURCE_ROOT

LEVELS = {int(v): v.name for v in Level}
COLORS = {0: "\x1b[32m", 1: "\x1b[33m", 2: "\x1b[31;1m", 3: "\x1b[90m"}


def fault_size(f: dict) -> str:
    if not f.get("unit"):
        return ""
    if f["kind"] == "noise":
        return f" sigma {f['size']:g} deg"
    return f" {f['size']:+g} {f['unit']}"


def ensure_bag(scenario_path, bag: Path, workers: int, rebuild: bool = False) -> tuple[Path, bool]:
    """The demo bag: taken if present for the same scenario, else rendered.  (path, built)."""
    from offline.bags.scenario import build_bag, load_scenario
    from offline.bags.score import load_ground_truth

    sc = load_scenario(scenario_path)
    if not rebuild and (bag / "metadata.yaml").is_file():
        try:
            if load_ground_truth(bag).get("scenario_hash") == sc.hash():
                return bag, False
        except (OSError, ValueError):
            pass
        print(f"demo: {bag} is from another version of {scenario_path}: rendering it again")
    if bag.exists():
        shutil.rmtree(bag)
    print(f"demo: rendering {sc.name} ({sc.duration:.0f} s, {int(sc.duration * sc.image_rate)} images 640x480) "
          f"into {bag} ...", flush=True)
    t = time.time()
    build_bag(sc, bag, workers=workers, progress=sys.stderr.isatty())
    print(f"demo: rendered in {time.time() - t:.0f} s", flush=True)
    return bag, True


class LiveTable:
    """Prints the latest joint statuses about once a second (redrawn in place on a terminal)."""

    def __init__(self, gt: dict, clock_ns, tty: bool | None = None, period: float | None = None):
        self.gt, self.clock_ns = gt, clock_ns
        self.tty = sys.stdout.isatty() if tty is None else tty
        self.period = period if period is not None else (1.0 if self.tty else 4.0)
        self.latest = None
        self._lines = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="demo_table", daemon=True)

    def on_diagnostics(self, arr):
        self.latest = arr

    def start(self):
        self._thread.start()

    def stop(self):
        self._stop.set()
        self._thread.join(timeout=2.0)

    def _run(self):
        while not self._stop.wait(self.period):
            if self.clock_ns() * 1e-9 - float(self.gt["start_time"]) > float(self.gt["duration"]) + 0.1:
                return  # the bag is over: keep the last table (after it, everything goes STALE)
            self.draw()

    def _active(self, t: float) -> str:
        out = []
        for f in self.gt["faults"]:
            if f["start"] <= t < f["end"]:
                out.append(f"{f['kind']} {f['joint_name']}{fault_size(f)}")
        for o in self.gt["occlusions"]:
            if o["start"] <= t < o["end"]:
                out.append(f"{o['target']} occluded")
        return ", ".join(out) or "none"

    def render(self) -> list[str]:
        t = self.clock_ns() * 1e-9 - float(self.gt["start_time"])
        arr = self.latest
        head = f"t = {max(0.0, t):5.1f} s / {self.gt['duration']:.0f} s   injected: {self._active(t)}"
        lines = [head]
        if arr is None:
            return lines + ["  (waiting for /diagnostics)"]
        pipe = next((s for s in arr.status if s.name.endswith(": pipeline")), None)
        if pipe is not None:
            v = {kv.key: kv.value for kv in pipe.values}
            lines[0] += (f"   node: {v.get('processing rate (Hz)', '?')} Hz, "
                         f"{v.get('frames processed', '?')} frames, dropped {v.get('frames dropped (busy)', '?')}")
        lines.append(f"  {'joint':9s} {'encoder':>9s} {'estimate':>9s} {'discrep.':>9s}  {'level':6s} message")
        for s in arr.status:
            if s.name.endswith(": pipeline"):
                continue
            v = {kv.key: kv.value for kv in s.values}
            lvl = s.level[0] if isinstance(s.level, (bytes, bytearray)) else int(s.level)
            name = LEVELS.get(lvl, str(lvl))
            if self.tty:
                name = f"{COLORS.get(lvl, '')}{name:6s}\x1b[0m"
            else:
                name = f"{name:6s}"
            lines.append(f"  {s.name.rsplit(': ', 1)[-1]:9s} {v.get('encoder (deg)', 'nan'):>9s} "
                         f"{v.get('estimate (deg)', 'nan'):>9s} {v.get('discrepancy (deg)', 'nan'):>9s}  {name} "
                         f"{s.message[:72]}")
        return lines

    def draw(self):
        lines = self.render()
        if self.tty:
            if self._lines:
                sys.stdout.write(f"\x1b[{self._lines}F")
            sys.stdout.write("".join(f"\x1b[K{ln}\n" for ln in lines))
            self._lines = len(lines)
        else:
            sys.stdout.write("\n".join(lines) + "\n\n")
        sys.stdout.flush()


def print_score(s: dict, report: Path) -> None:
    print("\nscore")
    print(f"  {'fault':44s} {'detected':10s} {'delay':>7s}  {'ERROR after':>11s}  {'alarm up':>8s}  "
          f"{'after the end':>13s}")
    for f in s["faults"]:
        what = f"{f['kind']} {f['joint_name']}{fault_size(f)}, {f['start']:.1f}-{f['end']:.1f} s"
        det = ("yes" if f["detected"] else "NO") + (" (STALE)" if f["kind"] == "dropout" and f["detected"] else "")
        d = f"{f['delay_s']:.2f} s" if f["delay_s"] is not None else "-"
        e = f"{f['error_delay_s']:.2f} s" if f.get("error_delay_s") is not None else "-"
        share = f"{100 * f['alarm_share']:.0f} %" if f.get("alarm_share") is not None else "-"
        after = f"{f['alarm_after_end_s']:.2f} s" if f.get("alarm_after_end_s") is not None else "-"
        print(f"  {what:44s} {det:10s} {d:>7s}  {e:>11s}  {share:>8s}  {after:>13s}")
    fa = s["false_alarms"]
    print(f"  false alarms on healthy stretches ({s['healthy_min'] * 60:.0f} s): {fa['warn_or_error']} "
          f"(WARN or worse), {fa['error']} reaching ERROR; {len(s['isolation_errors'])} alarms on other joints "
          "during faults")
    for o in s["occlusions"]:
        print(f"  occlusion {o['start']:.1f}-{o['end']:.1f} s ({o['target']}): low confidence on "
              f"{', '.join(o['joints'])} in {o['low_confidence_fraction'] * 100:.0f} % of the statuses, "
              f"{'ERROR' if o['any_error'] else 'no ERROR'}")
    cov = s.get("coverage")
    if cov and sum(cov["statuses"]):
        print("  checked against WARN / ERROR (% of the statuses): " + "  ".join(
            f"a{k + 1} {100 * w:.0f}/{100 * e:.0f}"
            for k, (w, e) in enumerate(zip(cov["warn_checked_fraction"], cov["error_checked_fraction"], strict=True))))
    e = s["estimation_error_deg"]["not_occluded"] or s["estimation_error_deg"]["all"]
    if e:
        print("  estimation error RMSE (deg, not occluded): " + "  ".join(f"a{k[-1]} {v['rmse']:.1f}"
                                                                     for k, v in e.items()))
    for k, c in s["criteria"].items():
        print(f"  {'PASS' if c['pass'] else 'FAIL'}  {k.replace('_', ' ')}")
    print(f"\nreport: {report}")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m offline.bags.demo", description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenario", default=str(SOURCE_ROOT / "config" / "scenarios" / "demo.yaml"))
    ap.add_argument("--bag", default=str(SOURCE_ROOT / "data" / "bags" / "demo"))
    ap.add_argument("--out", default=str(SOURCE_ROOT / "data" / "demo"), help="recording and report folder")
    ap.add_argument("--estimator", choices=("model", "oracle"), default="model",
                    help="model: the shipped model (default); oracle: the ground-truth test double")
    ap.add_argument("--model", default=None, help="ONNX model (default: the shipped models/kr6r900sixx.onnx)")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), help="render processes")
    ap.add_argument("--rebuild", action="store_true", help="render the demo bag again")
    ap.add_argument("--domain-id", type=int, default=None, help="ROS domain (default: a random private one)")
    ap.add_argument("--dashboard", action="store_true",
                    help="also serve the operator's web page (docs/dashboard.md) while the bag plays")
    ap.add_argument("--dashboard-port", type=int, default=8080, help="its port (on 127.0.0.1)")
    ap.add_argument("--dashboard-wait", type=float, default=10.0,
                    help="seconds between printing the page's address and starting the replay")
    a = ap.parse_args(argv)
    t_start = time.time()
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    domain = a.domain_id if a.domain_id is not None else random.SystemRandom().randint(1, 100)
    from offline.bags.bagrun import SessionError, shipped_model

    model = Path(a.model) if a.model else shipped_model()
    if a.estimator == "model" and not model.is_file():
        print(f"demo: error: the model {model} is missing (python -m offline.learn.pipeline makes it)", file=sys.stderr)
        return 2
    bag, _built = ensure_bag(a.scenario, Path(a.bag), a.workers, a.rebuild)
    from offline.bags.bagrun import Session
    from offline.bags.score import load_ground_truth, score

    gt = load_ground_truth(bag)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rec = out / "recording"
    print(f"demo: estimator {'model ' + str(model) if a.estimator == 'model' else 'oracle (test double)'}; "
          f"ROS domain {domain}; replaying {bag} ({gt['duration']:.0f} s)", flush=True)
    table = None
    dashboard = None
    try:
        if a.dashboard:
            from offline.bags.dashboard_child import DashboardChild

            dashboard = DashboardChild(port=a.dashboard_port, domain_id=domain,
                                       params={"image_topic": gt["topics"]["image"]})
        with Session(bag, rec, estimator=a.estimator, model_path=model if a.estimator == "model" else None,
                     domain_id=domain, params={"diagnostics_period_s": 0.5}) as s:
            if dashboard is not None:
                print(f"demo: the dashboard is at {dashboard.url} (open it now: the replay starts in "
                      f"{a.dashboard_wait:.0f} s; it is served until the bag ends)", flush=True)
                time.sleep(a.dashboard_wait)
            table = LiveTable(gt, s.replayer.bag_now_ns)
            s.on_diagnostics = table.on_diagnostics
            table.start()
            res = s.play(settle_s=1.5)
            table.stop()
    except (SessionError, RuntimeError) as e:
        if table is not None:
            table.stop()
        print(f"demo: error: {e}", file=sys.stderr)
        return 2
    finally:
        if dashboard is not None:
            dashboard.close()
    nc = res.node_counts
    print(f"\ndemo: replayed {res.published.get(gt['topics']['image'], 0)} images in {res.wall_s:.1f} s; the node "
          f"processed {nc.get('processed', '?')}, dropped {nc.get('dropped', '?')} while busy")
    summary, md, _js = score([(bag, rec)], out / "report", name="report", title="make demo: the demo scenario")
    print_score(summary, md)
    print(f"demo: done in {time.time() - t_start:.0f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
