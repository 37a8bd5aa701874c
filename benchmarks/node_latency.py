"""Latency of the estimator node: per stage and end to end, under a sustained 30 Hz camera.

A publisher process sends 640x480 rgb8 images at ``--rate`` Hz (stamp = the wall clock at
publish; by default 16 renders of the arm at random poses with the training randomization, so
that the clouds and the fit behave as on real frames) and joint states at 100 Hz; this process
runs the real ``EstimatorNode`` with the given model and records every processed frame.
Reported, p50 and p99 in ms:

* per stage, measured inside the node: decode, preprocess, onnx, fovea (the wrist's second
  stage: sampling, its network, lifting; 0 for a model without one), fit (the whole
  ``PoseFitter.fit`` call), publish;
* the fit split, measured offline on the same images: the pose estimator (eq. 4,
  ``PoseFitter.estimate``) and the optimizer with refinement (``fit`` minus ``estimate``);
* end to end: from the image's stamp (publisher's wall clock) to the estimated JointState
  published (same machine, same clock), so it includes DDS transport;
* backlog: input and processing rates, frames dropped while busy, and the trend of the
  end-to-end latency over the run (it must not grow).

    python benchmarks/node_latency.py                       # the shipped model -> benchmarks/results/
    python benchmarks/node_latency.py --model /tmp/tiny.onnx --out /tmp/bench   # any other model

Results go to ``<out>/node_latency.json`` and ``.md``.  Results in ``benchmarks/results`` are
for the shipped model only: another model needs an explicit ``--out``.
"""
from __future__ import annotations

import argparse
import glob
import json
import os
import platform
import random
import subprocess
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

from armpose_ros.params import JOINTS as PARAM_JOINTS  # noqa: E402

SHIPPED = ROOT / "models" / "kr6r900sixx.onnx"
TARGET_P50_MS, TARGET_P99_MS = 20.0, 40.0
JOINTS = list(PARAM_JOINTS)


RENDERED_CACHE = ROOT / "data" / "bench" / "node_latency"
RENDER_SEED = 2_000_003  # disjoint from the training seeds and the evaluation's


def render_images(n: int = 16) -> list[np.ndarray]:
    """``n`` fresh 640x480 renders of the arm at random valid poses, with the training randomization
    (cached as PNG under data/bench/): the clouds and the fit then behave as on real frames, which
    noise images do not give."""
    import cv2

    files = sorted(RENDERED_CACHE.glob("render_*.png"))
    if len(files) < n:
        from offline.evaluation.evaluate import TestRenderer

        RENDERED_CACHE.mkdir(parents=True, exist_ok=True)
        r = TestRenderer("gripper", RENDER_SEED)
        try:
            for i in range(n):
                bgr = cv2.cvtColor(r.make(i)["image"], cv2.COLOR_RGB2BGR)
                cv2.imwrite(str(RENDERED_CACHE / f"render_{i:03d}.png"), bgr)
        finally:
            r.close()
        files = sorted(RENDERED_CACHE.glob("render_*.png"))
    return [cv2.cvtColor(cv2.imread(str(f), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB) for f in files[:n]]


DEMO_BAG = ROOT / "data" / "bags" / "demo"  # made by `make demo` (offline.bags.demo)


def sequence_images(bag: Path = DEMO_BAG, n: int = 64) -> list[np.ndarray]:
    """The first ``n`` camera frames of a scenario bag (the demo bag by default): a continuous 30 Hz sequence, as a
    camera gives, where the random renders jump from pose to pose every frame."""
    from rosbags.highlevel import AnyReader

    from armpose_ros.image_decode import decode_image

    if not bag.exists():
        sys.exit(f"no bag at {bag}: run `make demo` (or python -m offline.bags.demo) first")
    out = []
    with AnyReader([bag]) as r:
        cons = [c for c in r.connections if c.msgtype == "sensor_msgs/msg/Image"]
        for c, _t, raw in r.messages(connections=cons):
            m = r.deserialize(raw, c.msgtype)
            out.append(decode_image(m.encoding, m.width, m.height, m.step, m.is_bigendian, m.data))
            if len(out) >= n:
                break
    if not out:
        sys.exit(f"{bag} holds no images")
    return out


def load_images(spec: str | None, n: int = 8) -> list[np.ndarray]:
    """``rendered`` (the default): renders of the arm at random poses; ``sequence``: the demo bag's first frames;
    ``noise``: synthetic noise; else a glob of 640x480 images."""
    import cv2

    if spec in (None, "rendered"):
        return render_images()
    if spec == "sequence":
        return sequence_images()
    if spec != "noise":
        files = sorted(glob.glob(spec))
        if not files:
            sys.exit(f"no images match {spec}")
        out = []
        for f in files[:64]:
            img = cv2.imread(f, cv2.IMREAD_COLOR)
            if img is None or img.shape[:2] != (480, 640):
                sys.exit(f"{f}: not a 640x480 image")
            out.append(cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
        return out
    rng = np.random.default_rng(0)
    base = np.full((480, 640, 3), 110, np.uint8)
    return [np.clip(base + rng.normal(0, 25, base.shape), 0, 255).astype(np.uint8) for _ in range(n)]


# --- the publisher process ----------------------------------------------------------------

def publisher_main(args) -> None:
    import rclpy
    from rclpy.qos import QoSProfile, ReliabilityPolicy
    from sensor_msgs.msg import Image, JointState

    from armpose_ros.image_decode import byte_array

    rclpy.init()
    node = rclpy.create_node("latency_publisher")
    ipub = node.create_publisher(Image, "image", QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE))
    jpub = node.create_publisher(JointState, "joint_states", 100)
    msgs = []
    for img in load_images(args.images):
        m = Image()
        m.height, m.width, m.encoding, m.step, m.is_bigendian = 480, 640, "rgb8", 640 * 3, 0
        m.header.frame_id = "camera_optical_frame"
        m.data = byte_array(img)
        msgs.append(m)
    deadline = time.monotonic() + 30
    while (ipub.get_subscription_count() == 0 or jpub.get_subscription_count() == 0) and time.monotonic() < deadline:
        time.sleep(0.01)
    js = JointState()
    js.name = JOINTS
    js.position = [0.0] * 6

    def stamp(msg):
        ns = time.time_ns()
        msg.header.stamp.sec, msg.header.stamp.nanosec = divmod(ns, 10**9)

    total = args.frames + args.warmup
    period, jperiod = 1.0 / args.rate, 0.01
    t0 = time.perf_counter()
    next_img, next_js, k = t0, t0, 0
    while k < total:
        now = time.perf_counter()
        if now >= next_js:
            stamp(js)
            jpub.publish(js)
            next_js += jperiod
        if now >= next_img:
            m = msgs[k % len(msgs)]
            stamp(m)
            ipub.publish(m)
            k += 1
            next_img = t0 + k * period
        time.sleep(max(0.0, min(next_img, next_js) - time.perf_counter()))
    time.sleep(0.5)
    node.destroy_node()
    rclpy.shutdown()


# --- the node under test --------------------------------------------------------------------

def scheduling_stalls(seconds: float) -> dict:
    """How often this machine stops a lone busy thread (no other work running): the gaps in a loop that only
    reads the clock.  On a virtual machine these pauses (tens of ms) come from outside and put a floor under
    any p99; they are reported beside the latency so that a reader can tell the two apart."""
    gaps, t_end = [], time.perf_counter() + seconds
    last = time.perf_counter()
    while last < t_end:
        t = time.perf_counter()
        if t - last > 0.002:
            gaps.append(t - last)
        last = t
    g = np.array(gaps) * 1e3
    return {"seconds": seconds, "over_10ms": int((g > 10).sum()), "over_20ms": int((g > 20).sum()),
            "over_40ms": int((g > 40).sum()), "max_ms": float(g.max()) if g.size else 0.0}


def pct(values, q) -> float:
    return float(np.percentile(values, q)) if len(values) else float("nan")


def offline_fit_split(onnx_path: Path, images, threads: int, fit_mode: str, n: int = 60) -> dict:
    """Time PoseFitter.estimate (eq. 4) and PoseFitter.fit on the same clouds, outside the node."""
    from armpose_ros.estimator import Estimator

    est = Estimator.load(onnx_path, threads=threads, fit_mode=fit_mode)
    f = est.fitter
    clouds = [est.runtime(img) for img in images]
    t_est, t_fit = [], []
    for k in range(n):
        P = f.average_views(clouds[k % len(clouds)])
        t = time.perf_counter()
        f.estimate(P)
        t_est.append(time.perf_counter() - t)
        t = time.perf_counter()
        f.fit(P)
        t_fit.append(time.perf_counter() - t)
    t_est, t_fit = np.array(t_est) * 1e3, np.array(t_fit) * 1e3
    opt = np.maximum(t_fit - t_est, 0.0)
    return {"estimator_eq4": {"p50": pct(t_est, 50), "p99": pct(t_est, 99)},
            "optimizer_and_refine": {"p50": pct(opt, 50), "p99": pct(opt, 99)},
            "fit_total": {"p50": pct(t_fit, 50), "p99": pct(t_fit, 99)}, "samples": n}


def run(args) -> dict:
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter

    from armpose_ros.ros.estimator_node import EstimatorNode

    images = load_images(args.images)  # renders (and caches) them before the publisher reads them
    records, lock = [], threading.Lock()

    def hook(rec):
        # wall clock when the estimate was published (the stamp is the publisher's wall clock)
        rec["e2e"] = time.time() - (time.monotonic() - rec["published"]) - rec["stamp"]
        with lock:
            records.append(rec)

    rclpy.init()
    params = [Parameter("model_path", value=str(args.model)), Parameter("onnx_threads", value=args.threads),
              Parameter("overlap_fovea", value=args.overlap_fovea == "on"),
              Parameter("scheduling", value=args.scheduling),
              Parameter("fit_mode", value=args.fit_mode), Parameter("image_reliability", value=args.reliability)]
    node = EstimatorNode(frame_hook=hook, parameter_overrides=params)
    if not node.ready:
        sys.exit(f"the node is not ready: {node.setup_error}")
    subs = None
    if args.debug_subscriber:
        from sensor_msgs.msg import Image, PointCloud2
        subs = rclpy.create_node("latency_debug_listener")
        subs.create_subscription(Image, "/armpose_estimator/debug_image", lambda m: None, 1)
        subs.create_subscription(PointCloud2, "/armpose_estimator/points", lambda m: None, 1)
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    if subs is not None:
        ex.add_node(subs)
    th = threading.Thread(target=ex.spin, daemon=True)
    th.start()
    cmd = [sys.executable, __file__, "--publisher", "--frames", str(args.frames), "--warmup", str(args.warmup),
           "--rate", str(args.rate), "--images", args.images]
    t_start = time.monotonic()
    pub = subprocess.run(cmd, env=os.environ.copy(), timeout=args.frames / args.rate * 4 + 120)
    duration = time.monotonic() - t_start
    time.sleep(0.5)
    counts = dict(node.counts)
    switches = node.scheduler.switches
    model_name = node.model_name
    ex.shutdown()
    th.join(timeout=5)
    node.destroy_node()
    if subs is not None:
        subs.destroy_node()
    rclpy.shutdown()
    if pub.returncode != 0:
        sys.exit(f"publisher failed ({pub.returncode})")

    recs = sorted(records, key=lambda r: r["stamp"])[args.warmup:]  # steady state only
    if len(recs) < 10:
        sys.exit(f"only {len(recs)} frames were processed after the warm-up")
    stages = {}
    for s in ("wait", "decode", "preprocess", "onnx", "fovea", "fit", "publish", "seeded"):
        v = np.array([r["timings"].get(s, np.nan) for r in recs]) * 1e3
        stages[s] = {"p50": pct(v, 50), "p99": pct(v, 99)}
    e2e = np.array([r["e2e"] for r in recs]) * 1e3
    inside = np.array([r["latency"] for r in recs]) * 1e3
    arr = np.array([r["arrival"] for r in recs])
    done = np.array([r["done"] for r in recs])
    third = max(1, len(e2e) // 3)
    slope = float(np.polyfit(np.arange(len(e2e)), e2e, 1)[0] * 100) if len(e2e) > 2 else float("nan")
    in_rate = (len(arr) - 1) / (arr[-1] - arr[0]) if len(arr) > 1 else float("nan")
    out_rate = (len(done) - 1) / (done[-1] - done[0]) if len(done) > 1 else float("nan")
    first_p50, last_p50 = pct(e2e[:third], 50), pct(e2e[-third:], 50)
    # a backlog grows by about a frame period per frame it falls behind; allow less than one period per
    # 100 frames of drift (load noise on a shared machine) and keep the tail within three periods
    period_ms = 1000.0 / args.rate
    no_backlog = bool(slope < period_ms and pct(e2e[-third:], 99) < 3 * period_ms)
    if args.records:  # every steady-state frame, for looking into the tail
        Path(args.records).parent.mkdir(parents=True, exist_ok=True)
        Path(args.records).write_text(json.dumps(recs))
    split = offline_fit_split(Path(args.model), images, args.threads, args.fit_mode)
    sent = args.frames + args.warmup
    result = {
        "benchmark": "node_latency",
        "date": datetime.now(UTC).isoformat(timespec="seconds"),
        "model": {"path": str(args.model), "name": model_name, "shipped": Path(args.model).resolve() == SHIPPED},
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(), "python": platform.python_version(),
                    "processor": platform.processor() or platform.machine(), "cpu": cpu_name()},
        "settings": {"frames": args.frames, "warmup": args.warmup, "rate_hz": args.rate, "threads": args.threads,
                     "fit_mode": args.fit_mode, "image": "640x480 rgb8", "image_qos": args.reliability,
                     "dds_profile": os.environ.get("FASTRTPS_DEFAULT_PROFILES_FILE"),
                     "images": args.images, "debug_subscriber": args.debug_subscriber,
                     "overlap_fovea": args.overlap_fovea == "on" and args.scheduling != "pipelined",
                     "scheduling": args.scheduling},
        "scheduling": {"mode": args.scheduling, "switches": switches,
                       "pipelined_frames": int(sum(bool(r.get("pipelined")) for r in recs)), "frames": len(recs)},
        "stages_ms": stages,
        "fovea_overlapped_frames": int(sum(bool(r.get("fovea_overlapped")) for r in recs)),
        "fit_split_ms": split,
        "node_latency_ms": {"p50": pct(inside, 50), "p99": pct(inside, 99)},
        "end_to_end_ms": {"p50": pct(e2e, 50), "p99": pct(e2e, 99), "max": float(e2e.max()), "frames": int(len(e2e)),
                          "over_p99_target": int((e2e > TARGET_P99_MS).sum())},
        "sustained": {"sent": sent, "processed": counts["processed"], "dropped_busy": counts["dropped"],
                      "lost_in_transport": sent - counts["processed"] - counts["dropped"] - counts["images_rejected"],
                      "lost_reported_by_dds": counts["lost"],
                      "input_rate_hz": in_rate, "processing_rate_hz": out_rate, "duration_s": duration,
                      "e2e_p50_first_third_ms": first_p50, "e2e_p50_last_third_ms": last_p50,
                      "e2e_trend_ms_per_100_frames": slope,
                      "node_latency_p50_first_third_ms": pct(inside[:third], 50),
                      "node_latency_p50_last_third_ms": pct(inside[-third:], 50),
                      "no_growing_backlog": no_backlog},
        "targets": {"e2e_p50_ms": TARGET_P50_MS, "e2e_p99_ms": TARGET_P99_MS,
                    "p50_met": bool(pct(e2e, 50) <= TARGET_P50_MS), "p99_met": bool(pct(e2e, 99) <= TARGET_P99_MS)},
    }
    return result


def markdown(r: dict) -> str:
    s, t, sus = r["stages_ms"], r["targets"], r["sustained"]
    fs = r["fit_split_ms"]
    lines = [
        "# Estimator node latency",
        "",
        f"Model `{r['model']['name']}` ({r['model']['path']}"
        f"{'' if r['model']['shipped'] else ', NOT the shipped model'}),"
        f" {r['settings']['frames']} frames of {r['settings']['image']} at {r['settings']['rate_hz']} Hz"
        f" ({r['settings']['images']}), onnxruntime threads {r['settings']['threads']}"
        f", scheduling `{r['scheduling']['mode']}` ({r['scheduling']['pipelined_frames']} of"
        f" {r['scheduling']['frames']} frames pipelined, {r['scheduling']['switches']} switches)"
        f"{', fovea overlapped' if r['settings'].get('overlap_fovea') else ''}, fit mode"
        f" `{r['settings']['fit_mode']}`; {r['machine']['cpus']} CPUs ({r['machine'].get('cpu', 'cpu not recorded')}),"
        f" {r['machine']['platform']}; {r['date']}.",
        "",
        "| stage | p50 (ms) | p99 (ms) |",
        "|---|---:|---:|",
    ]
    if "wait" in s:
        w = s["wait"]
        lines.append(f"| wait, arrival to the worker taking the image | {w['p50']:.2f} | {w['p99']:.2f} |")
    for k in ("decode", "preprocess", "onnx", "fovea"):
        lines.append(f"| {k} | {s[k]['p50']:.2f} | {s[k]['p99']:.2f} |")
    lines.append(f"| fit, total in the node | {s['fit']['p50']:.2f} | {s['fit']['p99']:.2f} |")
    lines.append(f"| &nbsp;&nbsp;pose estimator, eq. 4 (offline) | {fs['estimator_eq4']['p50']:.2f} | "
                 f"{fs['estimator_eq4']['p99']:.2f} |")
    lines.append(f"| &nbsp;&nbsp;optimizer + refinement (offline) | {fs['optimizer_and_refine']['p50']:.2f} | "
                 f"{fs['optimizer_and_refine']['p99']:.2f} |")
    lines.append(f"| publish | {s['publish']['p50']:.2f} | {s['publish']['p99']:.2f} |")
    n = r["node_latency_ms"]
    lines.append(f"| node, arrival to published | {n['p50']:.2f} | {n['p99']:.2f} |")
    e = r["end_to_end_ms"]
    lines.append(f"| **end to end**, stamp to published | **{e['p50']:.2f}** | **{e['p99']:.2f}** |")
    if "seeded" in s and np.isfinite(s["seeded"]["p50"]):
        lines.append(f"| after publishing: the encoder-seeded fit (the monitor's) | {s['seeded']['p50']:.2f} | "
                     f"{s['seeded']['p99']:.2f} |")
    lines += [
        "",
        f"Targets: end-to-end p50 <= {t['e2e_p50_ms']:.0f} ms: **{'met' if t['p50_met'] else 'NOT met'}**; "
        f"p99 <= {t['e2e_p99_ms']:.0f} ms: **{'met' if t['p99_met'] else 'NOT met'}**.",
        "",
        f"Sustained input: {sus['sent']} images sent, {sus['processed']} processed, {sus['dropped_busy']} dropped "
        f"while busy, {sus['lost_in_transport']} lost in transport ({r['settings']['image_qos']} QoS); input "
        f"{sus['input_rate_hz']:.1f} Hz, processed {sus['processing_rate_hz']:.1f} Hz. End-to-end p50 "
        f"{sus['e2e_p50_first_third_ms']:.2f} ms in the first third, {sus['e2e_p50_last_third_ms']:.2f} ms in the "
        f"last (trend {sus['e2e_trend_ms_per_100_frames']:+.2f} ms per 100 frames; in the node "
        f"{sus['node_latency_p50_first_third_ms']:.2f} -> {sus['node_latency_p50_last_third_ms']:.2f} ms): "
        f"**{'no growing backlog' if sus['no_growing_backlog'] else 'BACKLOG GROWS'}** (criterion: trend below one "
        f"frame period per 100 frames, last-third p99 below three periods).",
        "",
        f"Frames over {t['e2e_p99_ms']:.0f} ms end to end: {e.get('over_p99_target', '?')} of {e.get('frames', '?')}"
        + (f"; the fovea was read beside the first stage in {r['fovea_overlapped_frames']} of the "
           f"{e.get('frames', '?')} frames."
           if r["settings"].get("overlap_fovea") else "."),
        "",
    ]
    st = r["machine"].get("scheduling_stalls_before_run")
    if st:
        lines += [f"The machine itself, just before the run: a lone thread that only reads the clock (nothing "
                  f"else running) was stopped for more than 10 ms {st['over_10ms']} times in {st['seconds']:.0f} s, "
                  f"more than 20 ms {st['over_20ms']} times, more than 40 ms {st['over_40ms']} times ("
                  + (f"longest {st['max_ms']:.1f} ms" if st["max_ms"] > 0 else "none over 2 ms")
                  + "). Pauses like these land on the pipeline too and decide the p99.", ""]
    lines += [
        "Reproduce: `python benchmarks/node_latency.py` (see its docstring).",
        "",
    ]
    return "\n".join(lines)


def main(argv=None) -> None:
    from armpose_ros.dds import use_package_dds_profile

    use_package_dds_profile()  # as the node's executable does; the publisher process inherits it
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--model", default=str(SHIPPED), help="ONNX model (its .json beside it)")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--warmup", type=int, default=30)
    ap.add_argument("--rate", type=float, default=30.0)
    from armpose_ros.params import PARAMETERS

    ap.add_argument("--threads", type=int, default=int(PARAMETERS["onnx_threads"].default),
                    help="onnxruntime intra-op threads (default: the node's)")
    ap.add_argument("--fit-mode", default="refine", choices=["paper", "refine"])
    ap.add_argument("--scheduling", choices=["auto", "sequential", "pipelined"],
                    default=PARAMETERS["scheduling"].default,
                    help="the node's scheduling parameter (default: the node's)")
    ap.add_argument("--overlap-fovea", choices=["on", "off"],
                    default="on" if PARAMETERS["overlap_fovea"].default else "off",
                    help="the node's overlap_fovea parameter (default: the node's)")
    ap.add_argument("--reliability", default="reliable", choices=["best_effort", "reliable"],
                    help="the node's image subscription QoS (its image_reliability parameter)")
    ap.add_argument("--images", default="rendered",
                    help="rendered (default: 16 renders of the arm at random poses, cached under data/bench/), "
                         "sequence (the demo bag's first 64 frames: continuous motion), noise, or a glob of 640x480 "
                         "images to cycle")
    ap.add_argument("--debug-subscriber", action="store_true", help="also subscribe ~/debug_image and ~/points")
    ap.add_argument("--stall-probe-s", type=float, default=10.0,
                    help="seconds of measuring the machine's own scheduling stalls before the run (0: skip)")
    ap.add_argument("--records", default=None, help="also write every steady-state frame's timings to this JSON file")
    ap.add_argument("--out", default=None, help="output folder (default benchmarks/results, shipped model only)")
    ap.add_argument("--publisher", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.publisher:
        return publisher_main(args)
    if args.frames < 300 and args.out is None:
        sys.exit("the committed benchmark uses at least 300 frames")
    model = Path(args.model)
    if not model.is_file():
        sys.exit(f"model not found: {model}")
    if args.out is None and model.resolve() != SHIPPED:
        sys.exit("benchmarks/results holds the shipped model's figures: pass --out for another model")
    out = Path(args.out) if args.out else ROOT / "benchmarks" / "results"
    os.environ.setdefault("ROS_DOMAIN_ID", str(random.SystemRandom().randint(1, 100)))
    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    stalls = scheduling_stalls(args.stall_probe_s) if args.stall_probe_s > 0 else None
    result = run(args)
    result["machine"]["scheduling_stalls_before_run"] = stalls
    out.mkdir(parents=True, exist_ok=True)
    (out / "node_latency.json").write_text(json.dumps(result, indent=1) + "\n")
    (out / "node_latency.md").write_text(markdown(result))
    print(markdown(result))


if __name__ == "__main__":
    main()
