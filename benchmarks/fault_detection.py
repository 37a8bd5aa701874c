"""Long-run fault detection score: many injected encoder faults and long healthy stretches, replayed
through the estimator node with the shipped model, scored against the ground truth.

    python benchmarks/fault_detection.py                 # the shipped model -> benchmarks/results/
    python benchmarks/fault_detection.py --quick --estimator oracle --out /tmp/fd   # a 20 s smoke run

A plan of scenarios is made from ``--seed``: bags of ``--bag-length`` seconds (smooth random
motion, every fourth a pick-and-place cycle), each a sequence of healthy stretches (some with an
occluded wrist) and faults, until every kind (offset, drift, stuck, noise, dropout) has
``--faults-per-kind`` faults and the healthy stretches add up to ``--healthy-min`` minutes.
Offsets cover the acceptance sizes: 5-15 deg on joints 1-3, 10-20 deg on joints 4-5, 25-40 deg on
joint 6.  Each bag is rendered (640x480 rgb8, 30 Hz, mcap with zstd chunks), replayed once at
rate 1.0 (the node processes the newest image only, so a faster replay would drop frames) into
the in-process node while its outputs are recorded, then cut down to its ground truth and
encoder topics (``--keep-bags`` keeps the images) so the work folder stays small.

Results: ``<out>/fault_detection.json`` and ``.md`` (the acceptance criteria: no ERROR on healthy
stretches, at most 1 false WARN a minute, every offset >= 5 deg on joints 1-3 and >= 10 deg on
joints 4-5 detected within 1 s) plus one bag's timeline and error plots.  ``benchmarks/results`` is
for the shipped model only: another estimator needs an explicit ``--out``.  Expect about 20 minutes
of bags with the defaults: render time (about 1x real time on 2 cores) plus replay time (1x).
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import random
import shutil
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

RESULTS = ROOT / "benchmarks" / "results"

from offline.bags.scenario import KINDS, plan  # noqa: E402  (the run's plan)


def params_file_overrides(path) -> dict:
    """The estimator node's parameters in a ROS parameters YAML (``armpose_estimator: ros__parameters:``), checked
    against the node's declared names so a typo does not silently benchmark the defaults."""
    import yaml

    from armpose_ros.params import PARAMETERS

    try:
        d = yaml.safe_load(Path(path).read_text()) or {}
        p = dict(d["armpose_estimator"]["ros__parameters"])
    except (OSError, KeyError, TypeError, yaml.YAMLError) as e:
        sys.exit(f"--params-file {path}: not a parameters file for armpose_estimator ({type(e).__name__}: {e})")
    unknown = sorted(set(p) - set(PARAMETERS))
    if unknown:
        sys.exit(f"--params-file {path}: the estimator node has no parameter(s) {', '.join(unknown)}")
    return p


def run(args) -> int:
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.setdefault("MUJOCO_GL", "egl")
    from armpose_ros.replay import copy_bag
    from offline.bags.bagrun import benchmark_model_and_out, recorded_otherwise, run_session, stale_recording
    from offline.bags.scenario import build_bag, load_scenario
    from offline.bags.score import score

    model, out = benchmark_model_and_out(args.estimator, args.model, args.out, RESULTS)
    overrides = params_file_overrides(args.params_file) if args.params_file else {}
    if overrides and out.resolve() == RESULTS.resolve():
        sys.exit("--params-file needs --out: benchmarks/results holds the node's default settings' figures")
    work = Path(args.work)
    work.mkdir(parents=True, exist_ok=True)
    if args.quick:
        scen = [{"name": "fd_quick", "seed": args.seed, "duration": 20.0, "compression": "zstd",
                 "trajectory": {"kind": "smooth", "speed_fraction": 0.25},
                 "occlusions": [{"start": 2.0, "end": 4.0, "target": "wrist"}],
                 "faults": [{"kind": "offset", "joint": 2, "start": 5.0, "end": 7.0, "size": 10.0},
                            {"kind": "stuck", "joint": 1, "start": 8.5, "end": 11.0},
                            {"kind": "drift", "joint": 3, "start": 12.0, "end": 15.0, "size": 4.0},
                            {"kind": "noise", "joint": 5, "start": 15.5, "end": 17.0, "size": 15.0},
                            {"kind": "dropout", "start": 17.5, "end": 19.5}]}]
    else:
        scen = plan(args.seed, args.faults_per_kind, args.healthy_min, args.bag_length)
    if args.blank_images:
        if args.estimator != "oracle":
            sys.exit("--blank-images only makes sense with --estimator oracle (a harness check)")
        scen = [dict(d, images="blank") for d in scen]
    if args.remonitor:
        return remonitor(args, scen, work, out, overrides)
    (work / "plan.json").write_text(json.dumps(scen, indent=1))
    n_faults = sum(len(s["faults"]) for s in scen)
    total = sum(s["duration"] for s in scen)
    print(f"fault_detection: {len(scen)} bags, {total / 60:.1f} min, {n_faults} faults; work folder {work}",
          flush=True)
    domain = random.SystemRandom().randint(1, 100)
    params = {**overrides, "diagnostics_period_s": 0.5, "onnx_threads": args.onnx_threads}
    pairs = []
    kept_otherwise: list[dict] = []  # --rescore: recordings kept although this run would make them otherwise
    n_kept = 0
    t0 = time.time()
    for i, d in enumerate(scen):
        sc = load_scenario(d)
        bag = work / "bags" / sc.name
        truth = work / "truth" / sc.name
        rec = work / "recordings" / sc.name
        done = (rec / "session.json").is_file() and (truth / "metadata.yaml").is_file() and \
            json.loads((truth / "faults.json").read_text()).get("scenario_hash") == sc.hash()
        if done and not args.restart:  # kept only if made as this run would make it (or with --rescore)
            stale = stale_recording(rec) or recorded_otherwise(rec, args.estimator, model, params,
                                                               not args.node_process)
            if stale and args.rescore:
                kept_otherwise.append({"bag": sc.name, "why": stale})
            if not stale or args.rescore:
                print(f"[{i + 1}/{len(scen)}] {sc.name}: already replayed, kept", flush=True)
                pairs.append((truth, rec))
                n_kept += 1
                continue
            print(f"[{i + 1}/{len(scen)}] {sc.name}: the earlier replay is stale ({stale}): replaying", flush=True)
        kept_bag = args.reuse_bags and (bag / "faults.json").is_file() and \
            json.loads((bag / "faults.json").read_text()).get("scenario_hash") == sc.hash()
        for p in (truth, rec) if kept_bag else (bag, truth, rec):
            if p.exists():
                shutil.rmtree(p)
        t = time.time()
        if not kept_bag:
            build_bag(sc, bag, workers=args.workers, progress=False)
        t_render = time.time() - t
        t = time.time()
        res = run_session(bag, rec, estimator=args.estimator, model_path=model if args.estimator == "model" else None,
                          domain_id=domain, rate=1.0, settle_s=1.5, in_process=not args.node_process,
                          params=params)
        copy_bag(bag, truth)
        if not args.keep_bags:
            shutil.rmtree(bag)
        nc = res.node_counts
        print(f"[{i + 1}/{len(scen)}] {sc.name}: {sc.duration:.0f} s, {len(sc.faults)} faults; rendered in "
              f"{t_render:.0f} s, replayed in {time.time() - t:.0f} s; processed {nc.get('processed')} dropped "
              f"{nc.get('dropped')} (elapsed {(time.time() - t0) / 60:.1f} min)", flush=True)
        pairs.append((truth, rec))
    report_dir = work / "report"
    s, md, js = score(pairs, report_dir, name="fault_detection", title="Fault detection (long run)")
    s["run"] = {"date": datetime.now(UTC).isoformat(timespec="seconds"), "seed": args.seed, "quick": args.quick,
                "faults_per_kind": args.faults_per_kind, "healthy_min_target": args.healthy_min,
                "bag_length_s": args.bag_length, "estimator": args.estimator,
                "model": str(model) if args.estimator == "model" else None, "replay_rate": 1.0,
                "node": "child process" if args.node_process else "in-process",
                "bags_reused": bool(args.reuse_bags), "params_file": args.params_file, "overrides": overrides,
                "machine": platform.platform(),
                "cpus": os.cpu_count(), "wall_min": round((time.time() - t0) / 60, 2),
                "kept_otherwise": kept_otherwise}
    prev = out / "fault_detection.json"
    if n_kept == len(scen) and prev.is_file():  # nothing replayed now: the replay's own facts stay
        before = json.loads(prev.read_text()).get("run", {})
        if before.get("seed") == args.seed and before.get("estimator") == args.estimator:
            scored_at = s["run"]["date"]
            s["run"].update({k: before[k] for k in ("date", "node", "bags_reused", "wall_min", "machine")
                             if k in before}, rescored=scored_at)
    out.mkdir(parents=True, exist_ok=True)
    # the committed result: the JSON and markdown, plus the first bag's plots next to them
    plots = [Path(p) for b in s["bags"][:1] for p in b["plots"]]
    kept = []
    for p in plots:
        dst = out / f"fault_detection_{p.name}"
        shutil.copy2(p, dst)
        kept.append(str(dst))
    for b in s["bags"]:
        b["plots"] = [str(out / f"fault_detection_{Path(p).name}") for p in b["plots"] if Path(p) in plots]
    from offline.bags.score import write_report
    md, js = write_report(s, out, "fault_detection")
    print(f"\n{md}\n{js}\nfull report with every bag's plots: {report_dir / 'fault_detection.md'}")
    c = s["criteria"]
    for k, v in c.items():
        print(f"  {'PASS' if v['pass'] else 'FAIL'}  {k}")
    return 0 if s["pass"] else 1


def remonitor(args, scen, work: Path, out: Path, overrides: dict) -> int:
    """--remonitor: today's monitor (with --params-file's thresholds) on the inputs the last replays recorded,
    scored as the node's statuses would be (offline.bags.remonitor): minutes, not a replay."""
    from offline.bags import remonitor as rm
    from offline.bags.score import summarize, write_report

    if out.resolve() == RESULTS.resolve():
        sys.exit("--remonitor needs --out: benchmarks/results holds replays through the node")
    scores = []
    for d in scen:
        truth, rec = work / "truth" / d["name"], work / "recordings" / d["name"]
        try:
            scores.append(rm.score_bag(truth, rec, overrides, out_dir=out / "report", plots=False))
        except FileNotFoundError as e:
            sys.exit(f"--remonitor: {e}")
    s = summarize(scores, title="Fault detection (the monitor re-run offline on recorded inputs)")
    s["run"] = {"date": datetime.now(UTC).isoformat(timespec="seconds"), "seed": args.seed, "remonitor": True,
                "params_file": args.params_file, "overrides": overrides}
    out.mkdir(parents=True, exist_ok=True)
    md, js = write_report(s, out, "fault_detection")
    print(f"{md}\n{js}")
    for k, v in s["criteria"].items():
        print(f"  {'PASS' if v['pass'] else 'FAIL'}  {k}")
    return 0 if s["pass"] else 1


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--faults-per-kind", type=int, default=20)
    ap.add_argument("--healthy-min", type=float, default=10.0, help="minutes of healthy stretches (at least)")
    ap.add_argument("--bag-length", type=float, default=120.0, help="seconds per bag (about)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--estimator", choices=("model", "oracle"), default="model")
    ap.add_argument("--model", default=None, help="ONNX model (default: the shipped one)")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1), help="render processes")
    ap.add_argument("--onnx-threads", type=int, default=2)
    ap.add_argument("--node-process", action="store_true", help="run the node as a child process")
    ap.add_argument("--work", default=str(ROOT / "data" / "fault_detection"), help="bags, recordings, full report")
    ap.add_argument("--out", default=None, help="results folder (default: benchmarks/results, shipped model only)")
    ap.add_argument("--params-file", default=None,
                    help="a ROS parameters YAML (e.g. an edited copy of config/estimator.yaml) over the node's "
                         "defaults: a candidate threshold set; needs --out, since benchmarks/results is for the node's "
                         "defaults")
    ap.add_argument("--keep-bags", action="store_true", help="keep the rendered image bags")
    ap.add_argument("--restart", action="store_true", help="replay bags that were replayed already")
    ap.add_argument("--rescore", action="store_true",
                    help="keep every earlier replay, also one made otherwise (another model file, camera or node "
                         "parameters: listed in the results' run.kept_otherwise), and replay only the missing ones")
    ap.add_argument("--reuse-bags", action="store_true",
                    help="with --restart: replay the image bags kept by an earlier --keep-bags run (same plan) "
                         "instead of rendering them again")
    ap.add_argument("--remonitor", action="store_true",
                    help="no replay: run today's monitor on the inputs the last in-process replays recorded "
                         "(monitor_inputs.npz) and score it; needs --out")
    ap.add_argument("--quick", action="store_true", help="one 20 s bag with one fault of each kind (smoke test)")
    ap.add_argument("--blank-images", action="store_true", help="grey frames instead of rendering (with --estimator "
                                                                 "oracle: a fast check of the harness)")
    ap.add_argument("--plan-only", action="store_true", help="print the plan and exit")
    a = ap.parse_args(argv)
    if a.plan_only:
        scen = plan(a.seed, a.faults_per_kind, a.healthy_min, a.bag_length)
        kinds = {k: sum(f["kind"] == k for s in scen for f in s["faults"]) for k in KINDS}
        print(json.dumps({"bags": len(scen), "minutes": round(sum(s["duration"] for s in scen) / 60, 2),
                          "faults": kinds}, indent=1))
        return 0
    return run(a)


if __name__ == "__main__":
    sys.exit(main())
