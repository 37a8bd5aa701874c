"""Fuzz the estimator node with malformed images and joint states, interleaved with good frames.

    python benchmarks/fuzz.py                      # 25 rounds -> benchmarks/results/fuzz.{json,md}
    python benchmarks/fuzz.py --rounds 1 --out /tmp/fuzz

The real ``EstimatorNode`` runs in this process on a private ROS domain (localhost discovery, checked message
fields) with a test double of the estimator core that returns the true angles of each stamp, so what is tested
is the node: decoding, pairing, the monitor, the diagnostics.  Each round sends, for every kind of ``KINDS``, a
good frame (encoder samples around its stamp, then the image; its estimate must come back within 5 s: no hang, no
frame lost) and then one malformed message of that kind (a burst: 200 joint states and 10 images at once).

Checks: the node never stops (every good frame estimated), each kind's diagnostic reached ``/diagnostics`` (the
pipeline's ``rejected <topic>: <kind>`` key counted every message of it, and a pipeline WARN said its reason), and
the process's memory stayed flat (RSS growth from the end of the first round to the end under ``RSS_LIMIT_MB``).
"""
from __future__ import annotations

import argparse
import array
import gc
import json
import os
import random
import sys
import threading
import time
from datetime import UTC, datetime
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

RESULTS = ROOT / "benchmarks" / "results"
RSS_LIMIT_MB = 20.0
J = [f"joint_a{i}" for i in range(1, 7)]

# kind -> (topic, reason key or None for no rejection, text the pipeline must say)
KINDS = {
    "image_unsupported_encoding": ("image", "unsupported_encoding", "unsupported image encoding 'yuv422'"),
    "image_16_bit": ("image", "unsupported_encoding", "unsupported image encoding '16UC1'"),
    "image_empty": ("image", "bad_size", "is empty"),
    "image_size_mismatch": ("image", "size_mismatch", "but the camera calibration is 640x480"),
    "image_bad_endianness": ("image", "bad_endianness", "is_bigendian must be 0 or 1"),
    "image_step_too_small": ("image", "bad_step", "is less than width x 3 bytes"),
    "image_truncated": ("image", "short_data", "are needed"),
    "image_oversized": ("image", "long_data", "the fields do not describe it"),
    "image_zero_stamp": ("image", "zero_stamp", "image header.stamp is zero"),
    "image_stamp_past": ("image", "stamp_backwards", "image stamp went backwards"),
    "image_stamp_future": ("sync", "no_encoder_at_image", "image not compared: newest encoder sample is"),
    "joints_nan": ("joint_states", "nonfinite_position", "joint_a2=nan"),
    "joints_inf": ("joint_states", "nonfinite_position", "joint_a5=inf"),
    "joints_duplicate": ("joint_states", "duplicate_names", "duplicate joint name(s)"),
    "joints_missing": ("joint_states", "missing_joints", "joint_states lacks joint(s) joint_a5, joint_a6"),
    "joints_unknown_names": ("joint_states", "unknown_names", "include none of encoder_joint_names"),
    "joints_too_few_positions": ("joint_states", "length_mismatch", "3 positions for 6 names"),
    "joints_zero_stamp": ("joint_states", "zero_stamp", "joint_states header.stamp is zero"),
    "joints_stamp_past": ("joint_states", "stamp_backwards", "joint_states stamp went backwards"),
    "joints_clock_reset": ("joint_states", "clock_reset", "(clock reset?); encoder buffer cleared"),
    "burst": (None, None, ""),
}


def rss_mb() -> float:
    for line in Path("/proc/self/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024.0
    return float("nan")


def motion(t):
    return np.radians([20 * np.sin(t), -40 + 10 * np.sin(0.7 * t), 30 + 10 * np.cos(0.5 * t),
                       30 * np.sin(0.4 * t), 20 * np.sin(0.6 * t), 60 * np.sin(0.3 * t)])


def run(rounds: int = 25, seed: int = 0) -> dict:
    """The fuzz run; returns the results (``passed`` and the figures)."""
    os.environ.setdefault("ROS_PYTHON_CHECK_FIELDS", "1")
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    import rclpy
    from builtin_interfaces.msg import Time
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import Image, JointState

    from armpose_ros.camera import CameraModel
    from armpose_ros.estimator import Estimate
    from armpose_ros.image_decode import encode_rgb
    from armpose_ros.metadata import ModelMetadata
    from armpose_ros.paths import data_file
    from armpose_ros.ros.estimator_node import EstimatorNode

    robot = ModelMetadata.load(data_file("models", "kr6r900sixx.json")).robot
    camera = CameraModel.from_yaml(data_file("config", "camera.yaml"))

    class Truth:
        model_name, joint_names = "truth", J

        def __init__(self):
            self.robot, self.camera = robot, camera

        def estimate(self, image_rgb, stamp=None):
            return Estimate(q=motion(stamp), confidence=np.ones(6), kept=np.ones(4, bool), points=np.zeros((4, 3)),
                            stamp=stamp, timings={"preprocess": 0.0, "onnx": 0.0, "fit": 0.0})

    def to_time(t):
        sec, nsec = divmod(int(round(t * 1e9)), 10**9)
        return Time(sec=sec, nanosec=nsec)

    domain = int(os.environ.get("ROS_DOMAIN_ID") or random.Random(seed + os.getpid()).randint(101, 199))
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=domain)
    ex = SingleThreadedExecutor(context=ctx)
    hwid = f"fuzz_{os.getpid()}"
    node = EstimatorNode(Truth(), context=ctx, namespace="/fuzz", parameter_overrides=[
        Parameter("hardware_id", value=hwid), Parameter("diagnostics_period_s", value=0.1),
        Parameter("input_problem_hold_s", value=0.5), Parameter("encoder_timeout_s", value=5.0)])
    drv = rclpy.create_node("fuzz_driver", namespace="/fuzz", context=ctx)
    img_pub = drv.create_publisher(Image, "image", 10)
    js_pub = drv.create_publisher(JointState, "joint_states", 300)
    cond = threading.Condition()
    estimates, diags = [], []

    def add(lst, m):
        with cond:
            lst.append(m)
            cond.notify_all()

    drv.create_subscription(JointState, "/fuzz/armpose_estimator/joint_states", lambda m: add(estimates, m), 100)
    drv.create_subscription(DiagnosticArray, "/diagnostics",
                            lambda a: add(diags, a) if a.status and a.status[0].hardware_id == hwid else None, 100)
    ex.add_node(node)
    ex.add_node(drv)
    th = threading.Thread(target=ex.spin, daemon=True)
    th.start()
    good = encode_rgb(np.random.default_rng(seed).integers(0, 256, (480, 640, 3), dtype=np.uint8))[0]
    blobs = {n: array.array("B", bytes(n)) for n in (1280 * 480, 960 * 240, 1000 * 480, 1920 * 479, 1920 * 481)}

    def joints(t, names=J, pos=None):
        m = JointState()
        m.header.stamp = to_time(t)
        m.name = list(names)
        m.position = [float(v) for v in (motion(t) if pos is None else pos)]
        js_pub.publish(m)

    def image(t, encoding="rgb8", width=640, height=480, step=1920, data=None, big=0):
        m = Image()
        m.header.stamp = to_time(t)
        m.width, m.height, m.encoding, m.step, m.is_bigendian = width, height, encoding, step, big
        m.data = good if data is None else data
        img_pub.publish(m)
        return m.header.stamp

    def wait(pred, timeout):
        end = time.monotonic() + timeout
        with cond:
            while not pred():
                left = end - time.monotonic()
                if left <= 0:
                    return False
                cond.wait(left)
        return True

    end = time.monotonic() + 10
    while not (img_pub.get_subscription_count() and js_pub.get_subscription_count()
               and node._joint_pub.get_subscription_count() and node._diag_pub.get_subscription_count()):
        assert time.monotonic() < end, "the fuzz driver and the node did not match"
        time.sleep(0.01)

    state = {"t": 10_000.0}
    sent = dict.fromkeys(KINDS, 0)
    said = dict.fromkeys(KINDS, False)

    def pipes_since(n):
        return [next(s for s in a.status if s.name.endswith(": pipeline")) for a in diags[n:]]
    good_sent = good_done = hangs = 0

    def good_frame():
        nonlocal good_sent, good_done, hangs
        state["t"] += 0.05
        t = state["t"]
        joints(t - 0.01)
        joints(t + 0.01)
        n = len(estimates)
        stamp = image(t)
        good_sent += 1
        if wait(lambda: any(e.header.stamp == stamp for e in estimates[n:]), 5.0):
            good_done += 1
        else:
            hangs += 1

    def bad(kind):
        t = state["t"] + 0.02
        last_js = state["t"] + 0.01
        z = {"image_unsupported_encoding": lambda: image(t, "yuv422", step=1280, data=blobs[1280 * 480]),
             "image_16_bit": lambda: image(t, "16UC1", step=1280, data=blobs[1280 * 480]),
             "image_empty": lambda: image(t, width=0, step=0, data=array.array("B")),
             "image_size_mismatch": lambda: image(t, width=320, height=240, step=960, data=blobs[960 * 240]),
             "image_bad_endianness": lambda: image(t, big=7),
             "image_step_too_small": lambda: image(t, step=1000, data=blobs[1000 * 480]),
             "image_truncated": lambda: image(t, data=blobs[1920 * 479]),
             "image_oversized": lambda: image(t, data=blobs[1920 * 481]),
             "image_zero_stamp": lambda: image(0.0),
             "image_stamp_past": lambda: (joints(state["t"] - 3.0), image(state["t"] - 3.0)),
             "image_stamp_future": lambda: image(state["t"] + 1000.0),
             "joints_nan": lambda: joints(t, pos=[0.0, np.nan, 0, 0, 0, 0]),
             "joints_inf": lambda: joints(t, pos=[0.0, 0, 0, 0, np.inf, 0]),
             "joints_duplicate": lambda: joints(t, J + ["joint_a1"], [0.0] * 7),
             "joints_missing": lambda: joints(t + 0.6, J[:4], [0.0] * 4),
             "joints_unknown_names": lambda: joints(t, [f"x{i}" for i in range(6)], [0.0] * 6),
             "joints_too_few_positions": lambda: joints(t, J, [0.0] * 3),
             "joints_zero_stamp": lambda: joints(0.0),
             "joints_stamp_past": lambda: joints(last_js - 0.2, pos=[0.0] * 6),
             "joints_clock_reset": lambda: joints(last_js - 5.0, pos=[0.0] * 6),
             "burst": lambda: ([joints(t + 0.001 * k) for k in range(200)],
                               [image(t + 0.2 + 0.001 * k) for k in range(10)])}
        topic, reason, text = KINDS[kind]
        n = len(diags)
        z[kind]()
        sent[kind] += 1
        if reason is not None:  # wait until /diagnostics says it (an image must be taken before the next replaces it)
            said[kind] |= wait(lambda: any(text in p.message and p.level == b"\x01" for p in pipes_since(n)), 3.0)
        if kind == "joints_missing":
            state["t"] += 0.6
        if kind == "burst":
            state["t"] += 0.3
            time.sleep(0.3)  # let the burst's images be taken or dropped

    t0 = time.monotonic()
    rss = []
    kinds = list(KINDS)
    for r in range(rounds):
        random.Random(seed * 1000 + r).shuffle(kinds)
        for kind in kinds:
            good_frame()
            bad(kind)
        good_frame()
        time.sleep(0.3)
        with cond:  # the driver's own records are not the node's memory: keep only the newest status
            del diags[:-1]
            del estimates[:]
        gc.collect()
        rss.append(rss_mb())
    time.sleep(0.5)
    wall = time.monotonic() - t0
    # what the diagnostics said, per kind
    pipes = [next(s for s in a.status if s.name.endswith(": pipeline")) for a in diags]
    last = {kv.key: kv.value for kv in pipes[-1].values}
    by_kind = {}
    for kind, (topic, reason, _text) in KINDS.items():
        if reason is None:
            by_kind[kind] = {"sent": sent[kind], "ok": True, "note": "no rejection expected"}
            continue
        key = f"rejected {topic}: {reason}"
        count = int(last.get(key, "0").split(",")[0])
        shared = sum(sent[k] for k, v in KINDS.items() if v[:2] == (topic, reason))
        by_kind[kind] = {"sent": sent[kind], "key": key, "counted": count, "warn_said_reason": said[kind],
                         "ok": said[kind] and count >= shared}
    ex.shutdown()
    th.join(timeout=5)
    node.destroy_node()
    drv.destroy_node()
    rclpy.shutdown(context=ctx)
    growth = float(rss[-1] - rss[0]) if len(rss) > 1 else 0.0
    bad_total = sum(sent.values())
    res = {"date": datetime.now(UTC).strftime("%Y-%m-%d"), "rounds": rounds, "kinds": len(KINDS),
           "malformed_messages": bad_total + sent["burst"] * 209, "malformed_events": bad_total,
           "good_frames_sent": good_sent, "good_frames_estimated": good_done, "hangs": hangs,
           "node_alive": node_alive(node), "rss_mb_first_round": round(rss[0], 1), "rss_mb_end": round(rss[-1], 1),
           "rss_growth_mb": round(growth, 1), "wall_s": round(wall, 1), "by_kind": by_kind,
           "frames_processed": int(last.get("frames processed", "0")),
           "frames_dropped_busy": int(last.get("frames dropped (busy)", "0"))}
    res["passed"] = bool(hangs == 0 and good_done == good_sent and all(v["ok"] for v in by_kind.values())
                         and (rounds < 3 or growth < RSS_LIMIT_MB))
    return res


def node_alive(node) -> bool:
    return all(not w.is_alive() for w in node._workers)  # after destroy_node the workers have ended cleanly


def write(res: dict, out: Path) -> None:
    out.mkdir(parents=True, exist_ok=True)
    (out / "fuzz.json").write_text(json.dumps(res, indent=1) + "\n")
    L = ["# Fuzz run against the estimator node", "",
         f"{res['date']}; `python benchmarks/fuzz.py --rounds {res['rounds']}`: the real `EstimatorNode` (a "
         "ground-truth test double of the estimator core), its topics over DDS on a private domain.", "",
         f"- **{res['malformed_events']} malformed sends of {res['kinds']} kinds** "
         f"({res['malformed_messages']} messages, bursts counted per message), interleaved with "
         f"{res['good_frames_sent']} good frames",
         f"- good frames estimated: **{res['good_frames_estimated']} / {res['good_frames_sent']}**, hangs: "
         f"{res['hangs']}; frames processed {res['frames_processed']}, dropped while busy "
         f"{res['frames_dropped_busy']} (a burst's images beyond the newest are replaced in the depth-1 image queue)",
         f"- memory (RSS of the process): {res['rss_mb_first_round']} MB after the first round, "
         f"{res['rss_mb_end']} MB at the end: **growth {res['rss_growth_mb']} MB** (limit {RSS_LIMIT_MB:g})",
         f"- wall time {res['wall_s']} s; **{'PASS' if res['passed'] else 'FAIL'}**", "",
         "| kind | sent | key on the pipeline status | counted | WARN said the reason |", "|---|---:|---|---:|---|"]
    for k, v in res["by_kind"].items():
        L.append(f"| {k} | {v['sent']} | `{v.get('key', '-')}` | {v.get('counted', '-')} | "
                 f"{'yes' if v.get('warn_said_reason') else ('-' if 'key' not in v else 'NO')} |")
    L += ["", "Kinds sharing a key (e.g. the two unsupported encodings) are counted together."]
    (out / "fuzz.md").write_text("\n".join(L) + "\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rounds", type=int, default=25)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=RESULTS)
    a = ap.parse_args(argv)
    res = run(a.rounds, a.seed)
    write(res, a.out)
    print(json.dumps({k: v for k, v in res.items() if k != "by_kind"}, indent=1))
    return 0 if res["passed"] else 1


if __name__ == "__main__":
    sys.exit(main())
