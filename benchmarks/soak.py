"""Soak: a short scenario bag replayed in a loop at 30 Hz for 30 minutes through the estimator node with the
shipped model; the node's memory and processing rate over time.

    python benchmarks/soak.py                                    # the shipped model -> benchmarks/results/
    python benchmarks/soak.py --minutes 0.3 --estimator oracle --out /tmp/soak    # a smoke run

The bag (``config/scenarios/soak.yaml``: 20 s of healthy smooth motion, 640x480 rgb8 at 30 Hz) is
rendered once into ``data/bags/soak``.  The node runs as a child process (``python -m
offline.bags.bagrun node``, the real ``EstimatorNode``) so that its own memory is measured; the replay
loops with ``--shift-stamps`` semantics (header stamps keep increasing, as from a live camera).
Every ``--sample-s`` seconds: the node's RSS (``/proc/<pid>/status`` VmRSS) and, from its
pipeline status on /diagnostics, the processing rate, frames processed / dropped and latency.

Pass criteria: RSS growth under 50 MB (the mean of the last minute minus the mean of the minute after
a warm-up of ``--warmup-min``) and a steady processing rate (every full minute within 10 % of the
median minute, and the last five minutes' mean within 5 % of the first five's).
Results: ``<out>/soak.json`` and ``.md`` (and ``soak.png``).  ``benchmarks/results`` is for the shipped
model only.
"""
from __future__ import annotations

import argparse
import json
import os
import platform
import random
import sys
import threading
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

from machine import cpu_name  # noqa: E402

RESULTS = ROOT / "benchmarks" / "results"
GROWTH_LIMIT_MB = 50.0


def rss_mb(pid: int) -> float:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")


def analyse(samples: list[dict], warmup_min: float, minutes: float) -> dict:
    t = np.array([s["t"] for s in samples])
    rss = np.array([s["rss_mb"] for s in samples])
    proc = np.array([s["processed"] if s["processed"] is not None else np.nan for s in samples], float)
    w0 = warmup_min * 60.0
    base = rss[(t >= w0) & (t < w0 + 60.0)]
    last = rss[t >= t[-1] - 60.0]
    growth = float(np.nanmean(last) - np.nanmean(base)) if base.size and last.size else float("nan")
    after = t >= w0
    slope = float(np.polyfit(t[after] / 3600.0, rss[after], 1)[0]) if after.sum() > 2 else float("nan")
    # frames processed per full minute (from the node's counter; 10 s windows for a run under 3 minutes)
    win = 60.0 if t[-1] >= 180.0 else 10.0
    per_min = []
    for m in range(int(t[-1] // win)):
        a = np.flatnonzero((t >= m * win) & np.isfinite(proc))
        b = np.flatnonzero((t <= (m + 1) * win) & np.isfinite(proc))
        if a.size and b.size and t[b[-1]] > t[a[0]]:
            per_min.append(float((proc[b[-1]] - proc[a[0]]) / (t[b[-1]] - t[a[0]])))
    per_min = np.array(per_min)
    skip = int(np.ceil(warmup_min * 60.0 / win))
    steady_min = per_min[skip:] if per_min.size > skip else per_min
    med = float(np.median(steady_min)) if steady_min.size else float("nan")
    within = bool(steady_min.size and np.all(np.abs(steady_min - med) <= 0.10 * med))
    k = min(5, max(1, steady_min.size // 2))
    first5 = float(np.mean(steady_min[:k])) if steady_min.size else float("nan")
    last5 = float(np.mean(steady_min[-k:])) if steady_min.size else float("nan")
    drift = abs(last5 - first5) / first5 if first5 > 0 else float("nan")
    return {
        "rss_mb": {"start": round(float(rss[0]), 1),
                   "after_warmup": round(float(np.nanmean(base)), 1) if base.size else None,
                   "end": round(float(np.nanmean(last)), 1), "max": round(float(np.nanmax(rss)), 1),
                   "growth_after_warmup": round(growth, 2), "slope_mb_per_hour": round(slope, 2)},
        "processing_rate_hz": {"window_s": win, "per_minute": [round(x, 2) for x in per_min], "median": round(med, 2),
                               "first_minutes_mean": round(first5, 2), "last_minutes_mean": round(last5, 2),
                               "relative_change": round(drift, 4) if np.isfinite(drift) else None,
                               "all_minutes_within_10pct": within},
        "criteria": {
            "memory_growth_under_50MB": {"pass": bool(np.isfinite(growth) and growth < GROWTH_LIMIT_MB),
                                         "growth_mb": round(growth, 2)},
            "processing_rate_steady": {"pass": bool(within and np.isfinite(drift) and drift <= 0.05),
                                       "relative_change": round(drift, 4) if np.isfinite(drift) else None},
            "full_length": {"pass": bool(t[-1] >= minutes * 60.0 - 5.0), "replayed_min": round(t[-1] / 60.0, 2)},
        },
    }


def markdown(r: dict) -> str:
    a, run = r["analysis"], r["run"]
    L = ["# Soak: a looped bag through the estimator node", "",
         f"{run['minutes']:.1f} minutes of a {run['bag_seconds']:.0f} s bag looped at {run['image_rate']:.0f} Hz "
         f"(stamps shifted every loop), estimator **{run['estimator']}**"
         + (f" ({run['model']})" if run.get("model") else "") + f", node as a {run['node']}; {run['date']}, "
         f"{run['machine']}, {run['cpus']} CPUs ({run.get('cpu', 'cpu not recorded')}).", "",
         "| criterion | result | |", "|---|---|---|"]
    for k, c in a["criteria"].items():
        L.append(f"| {k.replace('_', ' ')} | {'PASS' if c['pass'] else 'FAIL'} | "
                 + ", ".join(f"{x}: {y}" for x, y in c.items() if x != "pass") + " |")
    m, p = a["rss_mb"], a["processing_rate_hz"]
    L += ["", "## Memory (RSS of the node process, MB)", "",
          f"start {m['start']}, after warm-up {m['after_warmup']}, end {m['end']}, max {m['max']}; growth after "
          f"warm-up {m['growth_after_warmup']} MB (limit {GROWTH_LIMIT_MB:.0f}), trend {m['slope_mb_per_hour']} MB/h.",
          "", f"## Processing rate (frames per second, per {p['window_s']:.0f} s)", "",
          f"median {p['median']} Hz; first minutes {p['first_minutes_mean']} Hz, last minutes "
          f"{p['last_minutes_mean']} Hz (change {p['relative_change']}); every minute within 10 % of the median: "
          f"{p['all_minutes_within_10pct']}.", "", "| window | " + " | ".join(str(i + 1) for i in range(len(
              p["per_minute"]))) + " |", "|---|" + "---|" * len(p["per_minute"]),
          "| Hz | " + " | ".join(f"{x:.1f}" for x in p["per_minute"]) + " |", "",
          f"Frames: processed {r['final'].get('frames processed')}, dropped while busy "
          f"{r['final'].get('frames dropped (busy)')}, lost in transport {r['final'].get('frames lost in transport')}; "
          f"latency p50 {r['final'].get('latency p50 (ms)')} ms, p99 {r['final'].get('latency p99 (ms)')} ms; "
          f"scheduling {r['final'].get('scheduling', 'not reported')} (last values of the pipeline status).", "",
          "![soak](soak.png)"]
    return "\n".join(L) + "\n"


def plot(samples, path: Path):
    try:
        import matplotlib
        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return
    t = np.array([s["t"] for s in samples]) / 60.0
    fig, (a1, a2) = plt.subplots(2, 1, figsize=(10, 5.5), sharex=True)
    a1.plot(t, [s["rss_mb"] for s in samples], color="#1f6fd0")
    a1.set_ylabel("node RSS (MB)")
    a1.grid(alpha=0.3)
    a2.plot(t, [s["rate_hz"] for s in samples], color="#303030", lw=0.8)
    a2.set_ylabel("processing rate (Hz)")
    a2.set_xlabel("minutes")
    a2.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=80)
    plt.close(fig)


def main(argv=None) -> int:
    from armpose_ros.dds import use_package_dds_profile

    use_package_dds_profile()  # as the node's executable does; the node's process inherits it
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--minutes", type=float, default=30.0)
    ap.add_argument("--warmup-min", type=float, default=2.0)
    ap.add_argument("--sample-s", type=float, default=5.0)
    ap.add_argument("--scenario", default=str(ROOT / "config" / "scenarios" / "soak.yaml"))
    ap.add_argument("--bag", default=str(ROOT / "data" / "bags" / "soak"))
    ap.add_argument("--estimator", choices=("model", "oracle"), default="model")
    ap.add_argument("--model", default=None)
    ap.add_argument("--in-process", action="store_true", help="run the node in this process (RSS then includes the "
                                                              "replay)")
    ap.add_argument("--workers", type=int, default=min(2, os.cpu_count() or 1))
    ap.add_argument("--out", default=None)
    a = ap.parse_args(argv)
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    from offline.bags.bagrun import Session, benchmark_model_and_out
    from offline.bags.demo import ensure_bag
    from offline.bags.scenario import load_scenario

    model, out = benchmark_model_and_out(a.estimator, a.model, a.out, RESULTS)
    bag, _ = ensure_bag(a.scenario, Path(a.bag), a.workers)
    sc = load_scenario(a.scenario)
    domain = random.SystemRandom().randint(1, 100)
    samples: list[dict] = []
    stop = threading.Event()
    with Session(bag, None, estimator=a.estimator, model_path=model if a.estimator == "model" else None,
                 in_process=a.in_process, domain_id=domain, loop=True, shift_stamps=True,
                 params={"diagnostics_period_s": 1.0}) as s:
        pid = s.node_pid
        t0 = time.monotonic()

        def sample():
            while not stop.wait(a.sample_s):
                v = {}
                if s.latest_diag is not None:
                    pipe = next((x for x in s.latest_diag.status if x.name.endswith(": pipeline")), None)
                    v = {kv.key: kv.value for kv in pipe.values} if pipe is not None else {}
                def num(k, v=v):
                    return float(v[k]) if k in v and v[k] not in ("nan", "") else None
                samples.append({"t": round(time.monotonic() - t0, 2), "rss_mb": round(rss_mb(pid), 2),
                                "rate_hz": num("processing rate (Hz)"), "processed": num("frames processed"),
                                "dropped": num("frames dropped (busy)"), "latency_p50_ms": num("latency p50 (ms)"),
                                "loops": s.replayer.stats.loops})
                if len(samples) % max(1, int(60 / a.sample_s)) == 0:
                    x = samples[-1]
                    print(f"soak: {x['t'] / 60:5.1f} min  RSS {x['rss_mb']:.1f} MB  {x['rate_hz']} Hz  processed "
                          f"{x['processed']}  dropped {x['dropped']}  loops {x['loops']}", flush=True)
        th = threading.Thread(target=sample, daemon=True)
        th.start()
        st = s.replayer.play(duration_s=a.minutes * 60.0)
        time.sleep(min(2.0, a.sample_s))
        stop.set()
        th.join(timeout=a.sample_s + 2)
        final = {}
        if s.latest_diag is not None:
            pipe = next((x for x in s.latest_diag.status if x.name.endswith(": pipeline")), None)
            final = {kv.key: kv.value for kv in pipe.values} if pipe is not None else {}
    if len(samples) < 3:
        sys.exit("soak: too short to measure anything")
    r = {"run": {"date": datetime.now(UTC).isoformat(timespec="seconds"), "minutes": a.minutes,
                 "bag": str(bag), "bag_seconds": sc.duration, "image_rate": sc.image_rate, "loops": st.loops,
                 "estimator": a.estimator, "model": str(model) if a.estimator == "model" else None,
                 "node": "in-process node" if a.in_process else "child process", "machine": platform.platform(),
                 "cpus": os.cpu_count(), "cpu": cpu_name(), "max_replay_lateness_s": round(st.max_lateness_s, 4),
                 "dds_profile": os.environ.get("FASTRTPS_DEFAULT_PROFILES_FILE"),
                 "published": st.published},
         "analysis": analyse(samples, a.warmup_min if a.minutes > 2 * a.warmup_min else 0.0, a.minutes),
         "final": final, "samples": samples}
    r["pass"] = all(c["pass"] for c in r["analysis"]["criteria"].values())
    out.mkdir(parents=True, exist_ok=True)
    (out / "soak.json").write_text(json.dumps(r, indent=1))
    (out / "soak.md").write_text(markdown(r))
    plot(samples, out / "soak.png")
    print(f"{out / 'soak.md'}\n{out / 'soak.json'}")
    for k, c in r["analysis"]["criteria"].items():
        print(f"  {'PASS' if c['pass'] else 'FAIL'}  {k}")
    return 0 if r["pass"] else 1


if __name__ == "__main__":
    sys.exit(main())
