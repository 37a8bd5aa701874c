"""The estimator's end-to-end latency with the dashboard and a connected browser, beside its latency without.

Two runs of ``benchmarks/node_latency.py`` (same settings, one after the other): first the estimator alone, then
with the dashboard in its own process (``python -m armpose_ros.ros.dashboard_node``: it subscribes
``~/debug_image``, so the estimator draws its overlay, at most ``debug_image_max_hz``) and headless Chromium
showing its page (in a third process: live view at up to 10 fps, pushed state).  The criterion: the end-to-end
p50 with the dashboard is within 10 % of the p50 without.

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


def self_cpu_s() -> float:
    import resource

    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def children_cpu_s() -> float:
    import resource

    r = resource.getrusage(resource.RUSAGE_CHILDREN)  # the waited-for descendants: the browser and its helpers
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


def markdown(res: dict) -> str:
    a, b = res["without"], res["with_dashboard"]
    rows = [("end to end p50 (ms)", a["end_to_end_ms"]["p50"], b["end_to_end_ms"]["p50"]),
            ("end to end p99 (ms)", a["end_to_end_ms"]["p99"], b["end_to_end_ms"]["p99"]),
            ("node, arrival to published, p50 (ms)", a["node_latency_ms"]["p50"], b["node_latency_ms"]["p50"]),
            ("processing rate (Hz)", a["processing_rate_hz"], b["processing_rate_hz"]),
            ("frames dropped while busy", a["dropped_busy"], b["dropped_busy"])]
    br = res["browser"]
    dp = res["settings"].get("dashboard_parameters", {})
    lines = ["# Estimator latency with the dashboard", "",
             f"{res['settings']['frames']} frames of 640x480 rgb8 at {res['settings']['rate_hz']:g} Hz "
             f"({res['settings']['images']}), model `{res['model']}`, the node's default parameters; "
             f"{res['machine']['cpus']} CPUs ({res['machine']['cpu']}); {res['date']}. "
             "Without: the estimator alone. With: the dashboard in its own process (subscribed to ~/debug_image, so "
             "the estimator draws its overlay, at most debug_image_max_hz; dashboard parameters: "
             f"{', '.join(f'{k} {v}' for k, v in dp.items()) or 'defaults'}"
             ") and headless Chromium on the same machine showing the page "
             f"(it received {br.get('frames', '?')} live-view frames and {br.get('state_updates', '?')} state "
             "updates).", "",
             "| | without | with dashboard + browser | change |", "|---|---:|---:|---:|"]
    for name, x, y in rows:
        ch = f"{100 * (y - x) / x:+.1f} %" if isinstance(x, float) and x else f"{y - x:+g}"
        lines.append(f"| {name} | {x:.2f} | {y:.2f} | {ch} |" if isinstance(x, float)
                     else f"| {name} | {x} | {y} | {ch} |")
    cw = res.get("cpu_cores", {})
    if cw:
        lines += ["", "CPU used during the runs (cores: CPU time / wall time): estimator and image publisher "
                  f"{cw['without']['estimator_and_publisher']:.2f} alone, "
                  f"{cw['with_dashboard']['estimator_and_publisher']:.2f} with the dashboard; the dashboard "
                  f"{cw['with_dashboard']['dashboard']:.2f}; the browser {cw['with_dashboard']['browser']:.2f} "
                  "(over its whole life, page load included)."]
    c = res["criterion"]
    lines += ["", f"Criterion: end-to-end p50 with the dashboard within {100 * LIMIT:.0f} % of the p50 without: "
              f"**{'met' if c['met'] else 'NOT met'}** ({100 * c['p50_change']:+.1f} %).", "",
              "One run each, one after the other, on a shared machine: differences of a few per cent are within "
              "the run-to-run spread. Reproduce: `python benchmarks/dashboard_latency.py`.", ""]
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
    print("dashboard_latency: run 1, the estimator alone", flush=True)
    c0, w0 = self_cpu_s(), time.monotonic()
    without = node_latency.run(args)
    cpu = {"without": {"estimator_and_publisher": (self_cpu_s() - c0) / (time.monotonic() - w0)}}
    print("dashboard_latency: run 2, with the dashboard and a browser", flush=True)
    run_s = (a.frames + a.warmup) / a.rate + 40
    dash_params = dict(kv.split("=", 1) for kv in a.set)
    with DashboardChild(port=0, params=dash_params) as dash:
        b0, bw = children_cpu_s(), time.monotonic()
        browser = subprocess.Popen([sys.executable, __file__, "--browser", dash.url, "--seconds", str(run_s)],
                                   stdout=subprocess.PIPE, text=True)
        time.sleep(5)  # the page is open and connected
        c0, d0, w0 = self_cpu_s(), proc_cpu_s(dash.proc.pid), time.monotonic()
        with_dash = node_latency.run(args)
        w = time.monotonic() - w0
        cpu["with_dashboard"] = {"estimator_and_publisher": (self_cpu_s() - c0) / w,
                                 "dashboard": (proc_cpu_s(dash.proc.pid) - d0) / w}
        out, _ = browser.communicate(timeout=run_s + 60)
        cpu["with_dashboard"]["browser"] = (children_cpu_s() - b0) / (time.monotonic() - bw)
    seen = json.loads(out.strip().splitlines()[-1]) if out.strip() else {}
    p0, p1 = without["end_to_end_ms"]["p50"], with_dash["end_to_end_ms"]["p50"]
    res = {"benchmark": "dashboard_latency", "date": datetime.now(UTC).isoformat(timespec="seconds"),
           "model": without["model"]["name"], "machine": without["machine"],
           "settings": {"frames": a.frames, "warmup": a.warmup, "rate_hz": a.rate, "images": a.images,
                        "dashboard_parameters": dash_params},
           "without": summary(without), "with_dashboard": summary(with_dash), "browser": seen,
           "cpu_cores": cpu,  # CPU time / wall time of each process during its run (1.0: one core busy)
           "criterion": {"limit": LIMIT, "p50_change": (p1 - p0) / p0, "met": bool(p1 <= (1 + LIMIT) * p0)}}
    dest = Path(a.out) if a.out else ROOT / "benchmarks" / "results"
    dest.mkdir(parents=True, exist_ok=True)
    (dest / "dashboard_latency.json").write_text(json.dumps(res, indent=1) + "\n")
    (dest / "dashboard_latency.md").write_text(markdown(res))
    print(markdown(res))


if __name__ == "__main__":
    main()
