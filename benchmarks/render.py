"""Benchmark of the synthetic data generator (not a test).

    MUJOCO_GL=egl LP_NUM_THREADS=0 .venv/bin/python benchmarks/render.py [--frames 1500] [--generate 5000]

Measures, at the training input size of ``config/datagen.yaml`` (128x128 by default):

- images/s of ONE process making complete samples (``SampleGenerator.make``: pose sampling
  with collision checks, domain randomization, RGB + segmentation pass, depth, visibility
  labels, image noise / blur), with a per-stage breakdown;
- the same with 2 processes running at once (the machine has 2 cores);
- images/s at 640x480 with the full calibrated camera and full meshes (scenario bags);
- optionally (``--generate N``) an end-to-end ``offline.sim.datagen.generate`` run with 2
  workers, including compression and writing of the shards, extrapolated to 50k images,
  and the dataset size on disk per 1000 images.

The machine is shared: each rate is reported as the best and the median of chunks of 100
images, with the load average.  Writes ``benchmarks/results/render.json`` and ``.md``.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "0")

import numpy as np  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parent))
from machine import cpu_name  # noqa: E402

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))
RESULTS = ROOT / "benchmarks" / "results"


def _chunks(fn, n_frames: int, chunk: int = 100, start: int = 0) -> list[float]:
    rates = []
    for c in range(0, n_frames, chunk):
        t = time.perf_counter()
        for i in range(start + c, start + min(c + chunk, n_frames)):
            fn(i)
        rates.append(min(chunk, n_frames - c) / (time.perf_counter() - t))
    return rates


def _stats(rates) -> dict:
    return {"best": round(float(np.max(rates)), 1), "median": round(float(np.median(rates)), 1),
            "mean": round(float(len(rates) / np.sum(1.0 / np.asarray(rates))), 1)}


def _generator(overrides=None, seed: int = 0):
    from offline.sim.datagen import SampleGenerator, prepare
    from offline.sim.randomization import load_config

    cfg = load_config(ROOT / "config" / "datagen.yaml", overrides)
    return SampleGenerator(prepare(cfg), seed), cfg


def single_process(n_frames: int) -> dict:
    gen, cfg = _generator()
    for i in range(20):  # warm-up
        gen.make(10_000_000 + i)
    rates = _chunks(gen.make, n_frames)
    out = {"width": cfg.render.width, "height": cfg.render.height, "frames": n_frames, **_stats(rates)}
    out["breakdown_ms"] = breakdown(gen)
    gen.close()
    return out


def breakdown(gen, n: int = 200) -> dict:
    """Mean ms per image of each stage (same work as make(), timed separately)."""
    from offline.sim.randomization import degrade_image, jitter_camera, sample_scene
    from offline.sim.render import link_visibility

    cfg = gen.cfg
    t = dict(pose=0.0, camera_and_scene=0.0, render=0.0, visibility=0.0, noise_blur=0.0)
    for i in range(n):
        rng = gen.rng(20_000_000 + i)
        t0 = time.perf_counter()
        q = gen.checker.sample_one(rng)
        T = gen.checker.link_frames(q)
        t1 = time.perf_counter()
        cam = gen.stored_camera(jitter_camera(gen.setup.camera, cfg.camera_jitter, rng))
        S = gen.samples
        Ts = T[S.frame_index]
        P = np.einsum("sij,sj->si", Ts[:, :3, :3], S.points) + Ts[:, :3, 3]
        scene = sample_scene(cfg, rng, cam, P[::4], gen.renderer.robot_base_rgba, gen.renderer.robot_geom_links,
                             gen.renderer.n_materials)
        t2 = time.perf_counter()
        f = gen.renderer.render(q, cam, scene, link_frames=T)
        t3 = time.perf_counter()
        link_visibility(S, T, cam, f.depth, f.mask)
        t4 = time.perf_counter()
        degrade_image(f.rgb, cfg.noise, cfg.blur, rng)
        t5 = time.perf_counter()
        for k, a, b in (("pose", t0, t1), ("camera_and_scene", t1, t2), ("render", t2, t3),
                        ("visibility", t3, t4), ("noise_blur", t4, t5)):
            t[k] += (b - a) * 1e3 / n
    return {k: round(v, 3) for k, v in t.items()}


def _worker(args):
    n_frames, barrier, overrides = args
    gen, _ = _generator(overrides, seed=1)
    for i in range(20):
        gen.make(30_000_000 + i)
    barrier.wait()
    t = time.perf_counter()
    rates = _chunks(gen.make, n_frames)
    total = time.perf_counter() - t
    gen.close()
    return rates, total


def two_processes(n_frames: int) -> dict:
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    with ctx.Manager() as m:
        barrier = m.Barrier(2)
        with ctx.Pool(2) as pool:
            res = pool.map(_worker, [(n_frames, barrier, None)] * 2)
    per = [_stats(r) for r, _ in res]
    wall = max(t for _, t in res)
    return {"frames_per_process": n_frames, "total_images_per_second": round(2 * n_frames / wall, 1),
            "per_process": per}


def full_resolution(n_frames: int) -> dict:
    gen, cfg = _generator({"render": {"width": 640, "height": 480, "crop": "full", "mesh_reduction": 0.0}})
    for i in range(5):
        gen.make(40_000_000 + i)
    rates = _chunks(gen.make, n_frames, chunk=50)
    gen.close()
    return {"width": 640, "height": 480, "mesh_reduction": 0.0, "frames": n_frames, **_stats(rates)}


def end_to_end(n: int, workers: int = 2) -> dict:
    from offline.sim.datagen import generate

    with tempfile.TemporaryDirectory() as d:
        t = time.time()
        m = generate(Path(d) / "bench", n, seed=0, workers=workers, progress=False)
        wall = time.time() - t
    rate = n / wall
    return {"images": n, "workers": workers, "wall_seconds": round(wall, 1),
            "images_per_second": round(rate, 1),
            "extrapolated_50k_minutes": round(50_000 / rate / 60, 2),
            "bytes_per_1000_images": int(m["generation"]["bytes"] / n * 1000),
            "shard_size": m["shard_size"]}


def write(results: dict):
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "render.json").write_text(json.dumps(results, indent=2) + "\n")
    s, two, full = results["single_process"], results.get("two_processes"), results.get("full_resolution")
    lines = [
        "# Synthetic data generator: rendering speed",
        "",
        f"Machine: {results['machine']['cpu']}, {results['machine']['cores']} cores (shared with other work; "
        f"load average {results['machine']['load_before']} before, {results['machine']['load_after']} after). "
        f"MuJoCo {results['machine']['mujoco']} on EGL / Mesa llvmpipe, `LP_NUM_THREADS=0`.",
        "",
        "One image = pose sampling with collision checks, domain randomization, RGB pass + segmentation "
        "pass, metric depth, per-link visibility labels, noise / blur (`SampleGenerator.make`). "
        "Rates over chunks of 100 images: best / median.",
        "",
        "| setting | images/s, best chunk | images/s, median chunk | target |",
        "|---|---|---|---|",
        f"| 1 process, {s['width']}x{s['height']} | {s['best']} | {s['median']} | >= 150 |",
    ]
    if two:
        p0, p1 = two["per_process"]
        lines.append(f"| 2 processes at once, {s['width']}x{s['height']}: each process | {p0['best']} / {p1['best']} | "
                     f"{p0['median']} / {p1['median']} | |")
        lines.append(f"| 2 processes at once: total over the wall time | {two['total_images_per_second']} | | |")
    if full:
        lines.append(f"| 1 process, 640x480 full camera, full meshes | {full['best']} | {full['median']} | |")
    lines += ["", "Per-image breakdown, 1 process (ms): " + ", ".join(
        f"{k} {v}" for k, v in s["breakdown_ms"].items()) + "."]
    e = results.get("end_to_end")
    if e:
        lines += ["", f"End to end (`offline.sim.datagen.generate`, {e['workers']} workers, "
                  f"shards of {e['shard_size']} "
                  f"compressed npz, zlib level 3): {e['images']} images in {e['wall_seconds']} s = "
                  f"{e['images_per_second']} images/s, so 50k images take ~{e['extrapolated_50k_minutes']} min "
                  f"(extrapolated; target < 10 min). Size on disk: {e['bytes_per_1000_images'] / 1e6:.1f} MB per "
                  "1000 images."]
    c = results.get("cli_50k")
    if c:
        lines += ["", f"Measured once: `{c['command']}` took {c['wall_seconds']:.0f} s ({c['minutes']} min, wall, "
                  f"including process start-up) and wrote {c['mb'] / 1000:.2f} GB" + (f"; {c['note']}." if c.get("note")
                                                                                else ".")]
    (RESULTS / "render.md").write_text("\n".join(lines) + "\n")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=1500, help="images per measurement (1 process)")
    ap.add_argument("--two", type=int, default=1000, help="images per process with 2 processes (0: skip)")
    ap.add_argument("--full", type=int, default=150, help="images at 640x480 (0: skip)")
    ap.add_argument("--generate", type=int, default=0, help="end-to-end generation of N images (0: skip)")
    ap.add_argument("--cli-50k", default=None, metavar="SECONDS,MB",
                    help="record a separately measured run of "
                         "`python -m offline.sim.datagen --count 50000 --workers 2` "
                         "(wall seconds and MB on disk)")
    a = ap.parse_args(argv)
    import mujoco

    results = {"machine": {"cpu": cpu_name(), "cores": os.cpu_count(), "mujoco": mujoco.__version__,
                           "load_before": [round(x, 2) for x in os.getloadavg()]},
               "created": time.strftime("%Y-%m-%dT%H:%M:%S%z")}
    results["single_process"] = single_process(a.frames)
    print("1 process:", results["single_process"])
    if a.two:
        results["two_processes"] = two_processes(a.two)
        print("2 processes:", results["two_processes"])
    if a.full:
        results["full_resolution"] = full_resolution(a.full)
        print("640x480:", results["full_resolution"])
    if a.generate:
        results["end_to_end"] = end_to_end(a.generate)
        print("end to end:", results["end_to_end"])
    if a.cli_50k:
        sec, mb = (float(x) for x in a.cli_50k.split(","))
        results["cli_50k"] = {"command": "python -m offline.sim.datagen --out data/train --count 50000 --workers 2 "
                                         "--seed 0", "wall_seconds": sec, "minutes": round(sec / 60, 2), "mb": mb}
    results["machine"]["load_after"] = [round(x, 2) for x in os.getloadavg()]
    write(results)
    print(f"wrote {RESULTS / 'render.json'} and render.md")
    return 0


if __name__ == "__main__":
    sys.exit(main())
