"""The estimator's end-to-end latency with the dashboard and a connected browser, beside its latency without.

Two runs of ``benchmarks/node_latency.py`` (same settings, one after the other): first the estimator alone, then
with the dashboard in its own process (``python -m armpose_ros.ros.dashboard_node``: it subscribes the camera
images, the estimate and the encoders, and the page draws the skeletons, so the estimator does no work for it)
and headless Chromium showing its page (in a third process: live view at up to 10 fps, pushed state).  The
criterion: the end-to-end p50 with the dashboard is within 10 % of the p50 without.

    python benchmarks/dashboard_latency.py            # -> benchmarks/results/dashboard_latency.{json,md}
    python benchmarks/dashboard_latency.py --frames 300 --out /tmp/bench
"""
from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import subprocess
import sys
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "benchmarks"))

import node_latency  # noqa: E402

LIMIT = 0.10  # the dashboard may cost at most this fraction of the end-to-end p50


def browser_main(url: str, seconds: float) -> None:
    """The browser process: open the page, keep it open ``seconds``, print what it received (JSON)."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        b = p.chromium.launch(executable_path=shutil.which("chromium"), args=["--no-sandbox", "--disable-gpu"])
        page = b.new_page(viewport={"width": 1400, "height": 1250})
        page.goto(url)
        t_end = time.monotonic() + seconds
        while time.monotonic() < t_end:
            page.wait_for_timeout(500)
        out = {"frames": int(page.evaluate("document.body.dataset.frames || '0'")),
               "state_updates": int(page.evaluate("document.body.dataset.updates || '0'"))}
        b.close()
    print(json.dumps(out), flush=True)


def proc_cpu_s(pid: int) -> float:
    """CPU seconds (user + system, all threads) a running process has used, from /proc."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def rusage_cpu_s(children: bool = False) -> float:
    """CPU seconds of this process, or of its waited-for descendants (the browser and its helpers)."""
    import resource

    r = resource.getrusage(resource.RUSAGE_CHILDREN if children else resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def node_args(a) -> argparse.Namespace:
    """node_latency's settings at its defaults (the node's parameters), with this script's frame count."""
    from armpose_ros.params import PARAMETERS

    return argparse.Namespace(model=a.model, frames=a.frames, warmup=a.warmup, rate=a.rate,
                              threads=int(PARAMETERS["onnx_threads"].default), fit_mode="refine",
                              scheduling=PARAMETERS["scheduling"].default,
                              overlap_fovea="on" if PARAMETERS["overlap_fovea"].default else "off",
                              reliability="reliable", images=a.images, debug_subscriber=False, records=None)


def summary(r: dict) -> dict:
    s = r["sustained"]
    return {"end_to_end_ms": r["end_to_end_ms"], "node_latency_ms": r["node_latency_ms"],
            "stages_ms": r["stages_ms"], "processed": s["processed"], "sent": s["sent"],
            "dropped_busy": s["dropped_busy"], "processing_rate_hz": s["processing_rate_hz"]}


def _get(d: dict, path) -> float:
    for k in path:
        d = d[k]
    return float(d)


def markdown(res: dict) -> str:
    m0, m1 = res["median"]["without"], res["median"]["with_dashboard"]
    rows = [("end to end p50 (ms)", "end_to_end_p50_ms"), ("end to end p99 (ms)", "end_to_end_p99_ms"),
            ("node, arrival to published, p50 (ms)", "node_p50_ms"), ("processing rate (Hz)", "processing_rate_hz"),
            ("frames dropped while busy", "dropped_busy")]
    dp = res["settings"].get("dashboard_parameters", {})
    pairs = res["pairs"]
    lines = ["# Estimator latency with the dashboard", "",
             f"{res['settings']['frames']} frames of 640x480 rgb8 at {res['settings']['rate_hz']:g} Hz "
             f"({res['settings']['images']}), model `{res['model']}`, the node's default parameters; "
             f"{res['machine']['cpus']} CPUs ({res['machine']['cpu']}); {res['date']}. "
             f"{len(pairs)} pairs of runs, alternated: the estimator alone, then with the dashboard in its own "
             "process (subscribed to the camera images, the estimate and the encoders; the page draws the "
             f"skeletons; dashboard parameters: {', '.join(f'{k} {v}' for k, v in dp.items()) or 'defaults'}) and "
             "headless Chromium on the same machine showing the page (live-view frames received per pair: "
             f"{', '.join(str(p['browser'].get('frames', '?')) for p in pairs)}). Medians over the pairs:", "",
             "| | without | with dashboard + browser | change |", "|---|---:|---:|---:|"]
    for name, key in rows:
        x, y = m0[key], m1[key]
        ch = f"{100 * (y - x) / x:+.1f} %" if x else f"{y - x:+g}"
        lines.append(f"| {name} | {x:.2f} | {y:.2f} | {ch} |")
    lines += ["", "Each pair (end-to-end p50 without -> with, ms; CPU cores: estimator and publisher alone / with, "
              "dashboard, browser over its life):", ""]
    for k, p in enumerate(pairs):
        c = p["cpu_cores"]
        lines.append(f"- {k + 1}: {p['without']['end_to_end_ms']['p50']:.2f} -> "
                     f"{p['with_dashboard']['end_to_end_ms']['p50']:.2f}; "
                     f"{c['without']['estimator_and_publisher']:.2f} / "
                     f"{c['with_dashboard']['estimator_and_publisher']:.2f}, {c['with_dashboard']['dashboard']:.2f}, "
                     f"{c['with_dashboard']['browser']:.2f}")
    c = res["criterion"]
    lines += ["", f"Criterion: the median end-to-end p50 with the dashboard within {100 * LIMIT:.0f} % of the one "
              f"without: **{'met' if c['met'] else 'NOT met'}** ({100 * c['p50_change']:+.1f} %).", "",
              "On a shared machine one run's p50 moves by 10-20 % from the next; hence pairs, alternated, and "
              "medians. Reproduce: `python benchmarks/dashboard_latency.py`.", ""]
    return "\n".join(lines)


def main(argv=None) -> None:
    from armpose_ros.dds import use_package_dds_profile

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default=str(node_latency.SHIPPED))
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--warmup", type=int, default=30)
    ap.add_argument("--rate", type=float, default=30.0)
    ap.add_argument("--images", default="rendered", help="as node_latency.py's --images")
    ap.add_argument("--out", default=None, help="output folder (default benchmarks/results)")
    ap.add_argument("--pairs", type=int, default=3, help="alternated pairs of runs (without, with)")
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE",
                    help="a dashboard parameter for the second run (e.g. max_fps=5); default: the node's defaults")
    ap.add_argument("--browser", default=None, help=argparse.SUPPRESS)
    ap.add_argument("--seconds", type=float, default=60.0, help=argparse.SUPPRESS)
    a = ap.parse_args(argv)
    if a.browser:
        return browser_main(a.browser, a.seconds)
    if shutil.which("chromium") is None:
        sys.exit("chromium is not installed (make setup, or apt-get install -y chromium)")
    use_package_dds_profile()
    os.environ.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(1, 100)))
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    from offline.bags.dashboard_child import DashboardChild

    args = node_args(a)
    node_latency.load_images(a.images)  # renders and caches them before either run
    run_s = (a.frames + a.warmup) / a.rate + 40
    dash_params = dict(kv.split("=", 1) for kv in a.set)
    pairs = []
    for k in range(a.pairs):  # alternated: the machine's drift between runs falls on both sides alike
        print(f"dashboard_latency: pair {k + 1} of {a.pairs}: the estimator alone", flush=True)
        c0, w0 = rusage_cpu_s(), time.monotonic()
        without = node_latency.run(args)
        cpu = {"without": {"estimator_and_publisher": (rusage_cpu_s() - c0) / (time.monotonic() - w0)}}
        print(f"dashboard_latency: pair {k + 1} of {a.pairs}: with the dashboard and a browser", flush=True)
        with DashboardChild(port=0, params=dash_params) as dash:
            b0, bw = rusage_cpu_s(children=True), time.monotonic()
            browser = subprocess.Popen([sys.executable, __file__, "--browser", dash.url, "--seconds", str(run_s)],
                                       stdout=subprocess.PIPE, text=True)
            time.sleep(5)  # the page is open and connected
            c0, d0, w0 = rusage_cpu_s(), proc_cpu_s(dash.proc.pid), time.monotonic()
            with_dash = node_latency.run(args)
            w = time.monotonic() - w0
            cpu["with_dashboard"] = {"estimator_and_publisher": (rusage_cpu_s() - c0) / w,
                                     "dashboard": (proc_cpu_s(dash.proc.pid) - d0) / w}
            out, _ = browser.communicate(timeout=run_s + 60)
            cpu["with_dashboard"]["browser"] = (rusage_cpu_s(children=True) - b0) / (time.monotonic() - bw)
        seen = json.loads(out.strip().splitlines()[-1]) if out.strip() else {}
        pairs.append({"without": summary(without), "with_dashboard": summary(with_dash), "browser": seen,
                      "cpu_cores": cpu})  # CPU time / wall time of each process during its run (1.0: one core)
    med = lambda side, *path: float(np.median([_get(p[side], path) for p in pairs]))  # noqa: E731
    p0, p1 = med("without", "end_to_end_ms", "p50"), med("with_dashboard", "end_to_end_ms", "p50")
    res = {"benchmark": "dashboard_latency", "date": datetime.now(UTC).isoformat(timespec="seconds"),
           "model": without["model"]["name"], "machine": without["machine"],
           "settings": {"frames": a.frames, "warmup": a.warmup, "rate_hz": a.rate, "images": a.images,
                        "pairs": a.pairs, "dashboard_parameters": dash_params},
           "median": {side: {"end_to_end_p50_ms": med(side, "end_to_end_ms", "p50"),
                             "end_to_end_p99_ms": med(side, "end_to_end_ms", "p99"),
                             "node_p50_ms": med(side, "node_latency_ms", "p50"),
                             "processing_rate_hz": med(side, "processing_rate_hz"),
                             "dropped_busy": med(side, "dropped_busy")} for side in ("without", "with_dashboard")},
           "pairs": pairs,
           "criterion": {"limit": LIMIT, "p50_change": (p1 - p0) / p0, "met": bool(p1 <= (1 + LIMIT) * p0),
                         "on": "the median over the pairs of the end-to-end p50"}}
    dest = Path(a.out) if a.out else ROOT / "benchmarks" / "results"
    dest.mkdir(parents=True, exist_ok=True)
    (dest / "dashboard_latency.json").write_text(json.dumps(res, indent=1) + "\n")
    (dest / "dashboard_latency.md").write_text(markdown(res))
    print(markdown(res))


if __name__ == "__main__":
    main()
