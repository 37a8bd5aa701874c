"""Synthetic training data: rendered KR6 images with domain randomization, link masks and labels.

    python -m offline.sim.datagen --out data/train --count 50000 --workers 2 --seed 0

Each image ``i`` is made from its own generator ``np.random.default_rng([seed, i])``: the
pose (valid, see :mod:`offline.sim.poses`), the calibration jitter, the scene (distractors,
room, textures, lights, colours, see :mod:`offline.sim.randomization`) and the image noise.
So a dataset depends only on (config, seed, count), not on the number of workers or the
shard size; the texture bank is made from the seed alone.

Images are rendered directly at the network input size through the workspace crop of
the calibrated camera (``render.crop: workspace``; :func:`armpose_ros.preprocess.crop_camera`),
which is what the runtime's ``crop_and_resize`` produces from a real 640x480 frame.  Crop
pixels outside the real image (the runtime pads them with zeros) are black, background in
the mask and not visible.

Output folder: ``shard_00000.npz`` ... (compressed ``.npz``, ``render.shard_size`` images
each) and ``manifest.json``.  Per shard, for its ``n`` images:

==================  =====================  ==================================================
``images``          (n, H, W, 3) uint8     RGB after noise / blur
``masks``           (n, H, W) uint8        0 background, 1 base_link, 2..7 link_1..6, 8 distractor
``q``               (n, 6) float64         joint angles (rad), ``RobotModel.joint_names`` order
``visibility``      (n, 7) float32         per link (base_link, link_1..6): fraction of its
                                           camera-facing surface samples seen in the image
``K``               (n, 3, 3) float64      intrinsics of the stored image (jittered, cropped)
``T_base_camera``   (n, 4, 4) float64      jittered camera pose (optical frame) in the base frame
``index``           (n,) int64             image index (its RNG is ``[seed, index]``)
``n_distractors``   (n,) int16             objects in the scene, of which
``n_occluders``     (n,) int16             placed between the camera and the arm
``depth_mm``        (n, H, W) uint16       only with ``render.store_depth``; 0 = nothing
==================  =====================  ==================================================

Keypoint targets ``P_ref`` are not stored: :func:`offline.sim.dataset.targets` computes them
from ``q`` for any keypoint subset.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "0")

import numpy as np  # noqa: E402

from armpose_ros.camera import CameraModel  # noqa: E402
from armpose_ros.paths import SOURCE_ROOT, data_file  # noqa: E402
from offline.sim.randomization import (  # noqa: E402
    ConfigError,
    DatagenConfig,
    config_from_dict,
    degrade_image,
    jitter_camera,
    load_config,
    make_texture_bank,
    sample_scene,
)
from offline.sim.render import LINKS, MASK_NAMES  # noqa: E402

FORMAT = "armpose-synthetic-v1"
VISIBILITY_DEFINITION = (
    "per link (base_link, link_1..link_6; the tool belongs to link_6): area-uniform surface samples posed by "
    "kinematics; denominator = samples whose face normal points to the camera (cos > 0.1); a sample is seen if it "
    "projects into the stored (cropped) image, inside the real camera image, and either its pixel shows its own "
    "link in the mask (a link does not occlude itself) or the rendered depth has nothing in front of it beyond "
    "1.2 cm + 0.75 px footprint x tan(view angle) with its own link within 1 px; occlusion by other links, by "
    "distractors and the image border count")


# --------------------------------------------------------------------------------------
# setup and validation
# --------------------------------------------------------------------------------------
def resolve_path(p: str | os.PathLike) -> Path:
    p = Path(p)
    if p.is_absolute() or p.exists():
        return p
    return data_file(*p.parts) if p.parts and p.parts[0] in ("config", "models") else SOURCE_ROOT / p


@dataclass
class Setup:
    """What every worker needs, derived from the config once and checked before rendering."""

    cfg: DatagenConfig
    camera: CameraModel  # calibrated full-image camera
    crop: tuple[int, int, int, int] | None  # None: render the full image
    render_camera: CameraModel  # nominal camera of the stored images


def prepare(cfg: DatagenConfig, camera: CameraModel | None = None) -> Setup:
    """Resolve the camera and crop and check that the camera sees the robot; raises
    :class:`ConfigError` with a clear message otherwise (nothing is rendered here)."""
    from armpose_ros.preprocess import crop_camera, workspace_crop
    from offline.sim.poses import PoseChecker
    from offline.sim.render import render_camera
    from offline.sim.robot_mesh import kr6

    r = cfg.render
    if camera is None:
        path = resolve_path(r.camera)
        try:
            camera = CameraModel.from_yaml(path)
        except (FileNotFoundError, ValueError) as e:
            raise ConfigError(f"render.camera: {e}") from e
    desc, tool, cloud = kr6(r.tool)
    try:
        checker = PoseChecker(r.tool, **_pose_kwargs(cfg))
    except ValueError as e:
        raise ConfigError(f"poses: {e}") from e
    # the camera must see some of the robot: home pose and a few random valid poses
    rng = np.random.default_rng(0)
    qs = np.concatenate([np.zeros((1, desc.model.dof)), checker.sample(8, rng)])
    sub = slice(None, None, max(1, len(cloud.P_initial) // 3000))
    P = desc.model.pose_points(qs, cloud.P_initial[sub], cloud.labels[sub])
    seen = camera.project(P).in_image
    if not seen.any():
        raise ConfigError(
            f"render.camera: the camera ({camera.width}x{camera.height}, at "
            f"{np.round(camera.T_base_camera[:3, 3], 3).tolist()} m) sees no part of the robot at the home pose nor "
            "at 8 random poses: check the extrinsics (T_base_camera is the optical frame, z forward, in the base "
            "frame)")
    if r.crop == "workspace":
        try:
            crop = workspace_crop(camera)
        except ValueError as e:
            raise ConfigError(f"render.camera: {e}") from e
        rcam = crop_camera(camera, crop, (r.width, r.height))
    else:
        crop = None
        from dataclasses import replace
        sx, sy = r.width / camera.width, r.height / camera.height
        if abs(sx - sy) > 1e-9:
            raise ConfigError(f"render: crop 'full' needs the camera's aspect ratio; {r.width}x{r.height} vs "
                              f"{camera.width}x{camera.height}")
        from armpose_ros.preprocess import crop_intrinsics
        rcam = replace(camera, width=r.width, height=r.height,
                       K=crop_intrinsics(camera.K, (0, 0, camera.width, camera.height), (r.width, r.height)))
    rcam = render_camera(rcam)
    if not rcam.project(P).in_image.any():
        raise ConfigError("render: the rendered image (crop) contains no part of the robot")
    return Setup(cfg, camera, crop, rcam)


def _pose_kwargs(cfg: DatagenConfig) -> dict:
    p = cfg.poses
    return dict(floor_clearance=p.floor_clearance, self_clearance=p.self_clearance,
                check_self_collision=p.check_self_collision, check_floor=p.check_floor,
                limit_margin_deg=p.limit_margin_deg, ranges_deg=p.ranges_deg)


# --------------------------------------------------------------------------------------
# one image
# --------------------------------------------------------------------------------------
class SampleGenerator:
    """Renders image ``index`` of the dataset defined by (setup, seed)."""

    def __init__(self, setup: Setup, seed: int):
        from offline.sim.poses import PoseChecker
        from offline.sim.render import SceneRenderer, outside_image_region, surface_samples
        from offline.sim.robot_mesh import kr6

        self.setup, self.seed, self.cfg = setup, int(seed), setup.cfg
        r = self.cfg.render
        self.desc, self.tool, cloud = kr6(r.tool)
        self.model = self.desc.model
        fv = self.cfg.fovea
        self.fovea = None
        if fv.enabled:
            from armpose_ros.fovea import FoveaSpec

            self.fovea = FoveaSpec(fv.size, fv.half_width_m, tuple(fv.links))
            unknown = [n for n in fv.links if n not in self.model.link_index]
            if unknown:
                raise ConfigError(f"fovea.links: unknown link(s) {unknown}; the robot's: {self.model.links}")
            sel = np.isin(cloud.labels, [self.model.link_index[n] for n in fv.links])
            # the anchor: centroid of the dense cloud on the fovea's links (the run time uses its keypoints)
            self._fovea_P, self._fovea_labels = cloud.P_initial[sel], cloud.labels[sel]
        self.checker = PoseChecker(r.tool, **_pose_kwargs(self.cfg))
        self.textures = make_texture_bank(self.cfg.textures, self.seed)
        ss = self.ss = int(r.supersample)
        self.renderer = SceneRenderer(r.width * ss, r.height * ss, r.tool, self.textures,
                                      max_distractors=r.max_distractors, mesh_reduction=r.mesh_reduction,
                                      shadow_size=int(self.cfg.lights.shadow_size))
        self.samples = surface_samples(self.desc, self.renderer.tool, r.visibility_samples, seed=0)
        crop = setup.crop if setup.crop is not None else (0, 0, setup.camera.width, setup.camera.height)
        self.outside = (outside_image_region(setup.camera, setup.crop, (r.width, r.height))
                        if setup.crop is not None else None)
        self.outside_hi = (outside_image_region(setup.camera, setup.crop, (r.width * ss, r.height * ss))
                           if setup.crop is not None else None)
        self._crop = crop

    def close(self):
        self.renderer.close()

    def stored_camera(self, full: CameraModel, ss: int = 1) -> CameraModel:
        """The camera of the stored image (``ss`` = 1) or of the supersampled render, for a
        (jittered) full-image camera: cropped, resized, square pixels, no distortion."""
        from dataclasses import replace

        from armpose_ros.preprocess import crop_intrinsics

        r = self.cfg.render
        W, H = r.width * ss, r.height * ss
        K = crop_intrinsics(full.K, self._crop, (W, H))
        K[0, 0], K[0, 1] = K[1, 1], 0.0
        return replace(self.setup.render_camera, width=W, height=H, K=K, T_base_camera=full.T_base_camera)

    def _fovea_view(self, q, full: CameraModel, rng):
        """The fovea of this image in the calibrated camera's frame, and what it is for the jittered camera."""
        from armpose_ros.fovea import FoveaView

        fv = self.cfg.fovea
        P = self.model.pose_points(q, self._fovea_P, self._fovea_labels)
        anchor = self.setup.camera.to_camera(P.mean(axis=0))
        big = rng.uniform() < fv.outlier_prob
        anchor = anchor + rng.normal(size=3) * np.asarray(fv.outlier_noise_m if big else fv.anchor_noise_m)
        anchor[2] = max(anchor[2], 0.3)
        view = FoveaView.at(self.fovea, anchor)
        return view, self._jittered(view, full)

    def _jittered(self, view, full: CameraModel):
        """The fovea that the run time's sampling of a real image from the jittered camera amounts to.

        The run time maps fovea rays to pixels with the calibrated K; the jittered camera's pixel
        there looks along ``A d`` in its own frame, ``A = K_jit^-1 K_cal`` (focal and principal
        point error).  Near the fovea's centre that is the fovea turned to ``A z`` and zoomed by
        f_jit / f_cal; the camera pose error is in ``full``'s pose.
        """
        from dataclasses import replace as dc_replace

        from armpose_ros.fovea import fovea_rotation

        A = np.linalg.inv(full.K) @ self.setup.camera.K
        if np.allclose(A, np.eye(3)):
            return view
        K = view.K.copy()
        K[:2, :2] *= full.K[1, 1] / self.setup.camera.K[1, 1]
        return dc_replace(view, R=fovea_rotation(A @ view.R[:, 2]), K=K)

    def rng(self, index: int) -> np.random.Generator:
        return np.random.default_rng([self.seed, int(index)])

    def make(self, index: int, return_depth: bool = False, q=None) -> dict:
        """Image ``index``; ``q`` (rad) replaces the sampled pose (the evaluation's sweeps)."""
        import cv2

        from offline.sim.render import link_visibility

        cfg = self.cfg
        rng = self.rng(index)
        q_sampled = self.checker.sample_one(rng)  # drawn even when q is given: the rest of the image stays the same
        q = q_sampled if q is None else np.asarray(q, dtype=float)
        full = jitter_camera(self.setup.camera, cfg.camera_jitter, rng)
        T = self.checker.link_frames(q)
        view = jview = None
        if self.fovea is not None:
            # the anchor's error from a stream of its own: the scene stays the one the same index shows without
            # the fovea
            view, jview = self._fovea_view(q, full, np.random.default_rng([self.seed, int(index), 1]))
            cam_hi = jview.camera(full, self.fovea.size, self.ss)
        else:
            cam_hi = self.stored_camera(full, self.ss)
        S = self.samples
        Ts = T[S.frame_index]
        robot_points = np.einsum("sij,sj->si", Ts[:, :3, :3], S.points) + Ts[:, :3, 3]
        scene = sample_scene(cfg, rng, cam_hi, robot_points[::4], self.renderer.robot_base_rgba,
                             self.renderer.robot_geom_links, self.renderer.n_materials)
        frame = self.renderer.render(q, cam_hi, scene, link_frames=T)
        rgb, mask, depth = frame.rgb, frame.mask, frame.depth
        outside_hi, outside = self.outside_hi, self.outside
        if view is not None:  # fovea pixels outside the real image: the run time samples zeros there
            from armpose_ros.fovea import outside_mask

            outside_hi = outside_mask(full, jview, self.fovea.size * self.ss)
            outside = outside_mask(full, jview, self.fovea.size)
        if outside_hi is not None:
            rgb[outside_hi] = 0
            mask[outside_hi] = 0
            depth[outside_hi] = np.inf
        vis = link_visibility(S, T, cam_hi, depth, mask)
        if self.ss > 1:
            r, c = self.ss // 2, self.ss
            rgb = cv2.resize(rgb, (cfg.render.width, cfg.render.height), interpolation=cv2.INTER_AREA)
            mask = np.ascontiguousarray(mask[r::c, r::c])
            depth = np.ascontiguousarray(depth[r::c, r::c])
        if view is not None:
            cam = jview.camera(full, self.fovea.size)
        else:
            cam = self.stored_camera(full) if self.ss > 1 else cam_hi
        rgb = degrade_image(rgb, cfg.noise, cfg.blur, rng)
        if outside is not None:
            rgb[outside] = 0  # the runtime pads outside the real image with exact zeros
        out = dict(image=rgb, mask=mask, q=q, visibility=vis, K=cam.K, T_base_camera=cam.T_base_camera,
                   index=int(index), n_distractors=len(scene.distractors),
                   n_occluders=sum(o.occluder for o in scene.distractors))
        if view is not None:  # in the *calibrated* camera's frame: what the run time knows
            out.update(fovea_R=view.R.astype(np.float32), fovea_z0=np.float32(view.z0))
        if return_depth or cfg.render.store_depth:
            out["depth"] = depth
        return out


def depth_to_mm(depth: np.ndarray) -> np.ndarray:
    d = np.where(np.isfinite(depth), np.rint(depth * 1000.0), 0)
    return np.clip(d, 0, 65535).astype(np.uint16)


def stack_samples(samples: list[dict], store_depth: bool) -> dict:
    out = dict(
        images=np.stack([s["image"] for s in samples]),
        masks=np.stack([s["mask"] for s in samples]),
        q=np.stack([s["q"] for s in samples]).astype(np.float64),
        visibility=np.stack([s["visibility"] for s in samples]).astype(np.float32),
        K=np.stack([s["K"] for s in samples]).astype(np.float64),
        T_base_camera=np.stack([s["T_base_camera"] for s in samples]).astype(np.float64),
        index=np.array([s["index"] for s in samples], np.int64),
        n_distractors=np.array([s["n_distractors"] for s in samples], np.int16),
        n_occluders=np.array([s["n_occluders"] for s in samples], np.int16),
    )
    if store_depth:
        out["depth_mm"] = np.stack([depth_to_mm(s["depth"]) for s in samples])
    if "fovea_R" in samples[0]:
        out["fovea_R"] = np.stack([s["fovea_R"] for s in samples]).astype(np.float32)
        out["fovea_z0"] = np.array([s["fovea_z0"] for s in samples], np.float32)
    return out


# --------------------------------------------------------------------------------------
# shards and workers
# --------------------------------------------------------------------------------------
def save_npz(path, arrays: dict, level: int = 3):
    """Like ``np.savez_compressed`` (``np.load`` reads it) but at zlib level 3: 2.5x faster than
    numpy's default level on noisy images, for ~3 % more bytes."""
    import zipfile

    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=level) as zf:
        for key, value in arrays.items():
            with zf.open(key + ".npy", "w", force_zip64=True) as f:
                np.lib.format.write_array(f, np.asanyarray(value), allow_pickle=False)


def shard_name(k: int) -> str:
    return f"shard_{k:05d}.npz"


_WORKER: dict = {}


def _init_worker(setup: Setup, seed: int, counter):
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("LP_NUM_THREADS", "0")
    try:  # one process = one core: keep numpy / OpenCV single-threaded
        import cv2
        cv2.setNumThreads(1)
    except ImportError:  # pragma: no cover
        pass
    _WORKER["gen"] = SampleGenerator(setup, seed)
    _WORKER["counter"] = counter


def _write_shard(out: Path, k: int, start: int, n: int, gen: SampleGenerator, counter=None) -> dict:
    samples = []
    for i in range(start, start + n):
        samples.append(gen.make(i))
        if counter is not None:
            with counter.get_lock():
                counter.value += 1
    arrays = stack_samples(samples, gen.cfg.render.store_depth)
    path = out / shard_name(k)
    tmp = path.with_name(path.stem + ".tmp.npz")
    save_npz(tmp, arrays)
    os.replace(tmp, path)
    return {"shard": k, "file": path.name, "start": start, "count": n, "bytes": path.stat().st_size,
            "mean_visibility": np.round(arrays["visibility"].mean(0), 4).tolist()}


def _worker_shard(args):
    out, k, start, n = args
    return _write_shard(Path(out), k, start, n, _WORKER["gen"], _WORKER["counter"])


def code_version() -> dict:
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=SOURCE_ROOT, capture_output=True, text=True,
                              timeout=10)
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=SOURCE_ROOT,
                               capture_output=True, text=True, timeout=10)
        if head.returncode == 0:
            return {"git_commit": head.stdout.strip(), "dirty": bool(dirty.stdout.strip())}
    except (OSError, subprocess.SubprocessError):
        pass
    return {"git_commit": None, "dirty": None}


def _joint_names(cfg: DatagenConfig) -> list[str]:
    from offline.sim.robot_mesh import kr6
    return kr6(cfg.render.tool)[0].model.joint_names


def _versions() -> dict:
    import mujoco
    return {"python": sys.version.split()[0], "numpy": np.__version__, "mujoco": mujoco.__version__}


def _normalized_config(d):
    """A recorded config with the sections added since it was written at their defaults (which render what the
    older code did: e.g. ``fovea.enabled: false``), so an older dataset of the same config is recognized."""
    try:
        return config_from_dict(d).to_dict()
    except (ConfigError, TypeError):
        return d


def generate(out, count: int, seed: int = 0, workers: int = 1, config=None, overrides: dict | None = None,
             progress: bool = True, resume: bool = False, overwrite: bool = False,
             camera: CameraModel | None = None) -> dict:
    """Render ``count`` images into shards under ``out`` and write ``manifest.json``.

    ``config``: a path to a datagen YAML, a :class:`DatagenConfig`, or None (the package's
    ``config/datagen.yaml``).  ``workers`` > 1 uses that many processes (spawned, one
    renderer each).  ``resume`` keeps complete shards of an interrupted run with the same
    config and seed, and extends (or shortens) a complete dataset of the same config and seed
    to ``count``: image i depends only on (seed, i), so its full shards are kept as they are.
    All configuration errors are raised before any rendering.
    """
    if isinstance(count, bool) or not isinstance(count, (int, np.integer)) or count <= 0:
        raise ConfigError(f"count must be a positive integer, got {count!r}")
    if workers < 1:
        raise ConfigError(f"workers must be >= 1, got {workers}")
    if isinstance(config, DatagenConfig):
        cfg = config if not overrides else load_config(None, {**config.to_dict(), **overrides})
    else:
        cfg = load_config(resolve_path(config) if config is not None else data_file("config", "datagen.yaml"),
                          overrides)
    setup = prepare(cfg, camera)
    out = Path(out)
    manifest_path = out / "manifest.json"
    key = {"config": cfg.to_dict(), "seed": int(seed), "count": int(count)}
    reuse: dict[int, dict] = {}
    old_generation: dict = {}
    if manifest_path.exists():
        old = json.loads(manifest_path.read_text())
        old["config"] = _normalized_config(old.get("config"))
        same = {"config": old.get("config"), "seed": old.get("seed"), "count": old.get("count")} == key
        if resume and same:
            return old  # already complete
        if resume and old.get("config") == key["config"] and old.get("seed") == key["seed"]:
            reuse = {int(sh["shard"]): sh for sh in old.get("shards", [])}  # extend: keep the matching shards
            old_generation = {"count": int(old.get("count", 0)), **old.get("generation", {})}
        elif not overwrite:
            raise FileExistsError(f"{manifest_path} exists" + (" with another config / seed / count" if resume else "")
                                  + ": pass overwrite=True (--overwrite) or choose another folder")
        manifest_path.unlink()
    out.mkdir(parents=True, exist_ok=True)
    shard_size = int(cfg.render.shard_size)
    plan = [(k, s, min(shard_size, count - s)) for k, s in enumerate(range(0, count, shard_size))]
    partial = out / "partial.json"
    done: dict[int, dict] = {}
    if resume and partial.exists() and json.loads(partial.read_text()).get("key") == key:
        for k, s, n in plan:
            p = out / shard_name(k)
            if p.exists():  # shards are renamed into place only when complete
                done[k] = {"shard": k, "file": p.name, "start": s, "count": n, "bytes": p.stat().st_size}
    elif reuse:
        for k, s, n in plan:
            sh = reuse.get(k)
            if sh and (sh["start"], sh["count"]) == (s, n) and (out / sh["file"]).exists():
                done[k] = sh
        keep = {done[k]["file"] for k in done}
        for p in list(out.glob("shard_*.npz")):
            if p.name not in keep:
                p.unlink()
    else:
        for p in list(out.glob("shard_*.npz")) + list(out.glob("shard_*.tmp.npz")):
            p.unlink()
    partial.write_text(json.dumps({"key": key}))
    todo = [(k, s, n) for k, s, n in plan if k not in done]

    t0 = time.time()
    results = dict(done)
    bar = _progress(count, progress, initial=sum(d["count"] for d in done.values()))
    try:
        if workers == 1:
            gen = SampleGenerator(setup, seed)
            try:
                for k, s, n in todo:
                    results[k] = _write_shard(out, k, s, n, gen, None)
                    bar.update(n)
            finally:
                gen.close()
        else:
            import multiprocessing as mp

            ctx = mp.get_context("spawn")
            counter = ctx.Value("q", 0)
            with ctx.Pool(min(workers, len(todo)) or 1, initializer=_init_worker,
                          initargs=(setup, seed, counter)) as pool:
                pending = pool.imap_unordered(_worker_shard, [(str(out), k, s, n) for k, s, n in todo])
                seen = 0
                it = iter(pending)
                remaining = len(todo)
                while remaining:
                    try:
                        r = it.next(timeout=0.5)
                        results[r["shard"]] = r
                        remaining -= 1
                    except mp.TimeoutError:
                        pass
                    v = counter.value
                    bar.update(v - seen)
                    seen = v
    finally:
        bar.close()
    elapsed = time.time() - t0
    n_reused = sum(d["count"] for d in done.values())
    # an extended dataset's time counts its kept images at the rate they were first rendered
    seconds_reused = (float(old_generation.get("seconds", 0.0)) * n_reused / old_generation["count"]
                      if reuse and old_generation.get("count") else 0.0)

    manifest = {
        "format": FORMAT,
        "created": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
        "seed": int(seed),
        "count": int(count),
        "shard_size": shard_size,
        "shards": [results[k] for k, _, _ in plan],
        "image": {"width": cfg.render.width, "height": cfg.render.height},
        "crop": list(setup.crop) if setup.crop is not None else None,
        "camera": setup.camera.to_dict(),
        "render_camera": setup.render_camera.to_dict(),
        "tool": cfg.render.tool,
        "joint_names": list(_joint_names(cfg)),
        "links": list(LINKS),
        "mask_names": list(MASK_NAMES),
        "visibility": VISIBILITY_DEFINITION,
        "arrays": ["images", "masks", "q", "visibility", "K", "T_base_camera", "index", "n_distractors",
                   "n_occluders"] + (["depth_mm"] if cfg.render.store_depth else []),
        "config": cfg.to_dict(),
        "code_version": code_version(),
        "versions": _versions(),
        "generation": {"workers": int(workers), "seconds": round(seconds_reused + elapsed, 2),
                       "reused_images": int(n_reused) if reuse else 0,
                       "images_per_second": round(len(todo) and sum(n for _, _, n in todo) / max(elapsed, 1e-9), 2),
                       "bytes": int(sum(r["bytes"] for r in results.values()))},
    }
    tmp = manifest_path.with_suffix(".tmp")
    tmp.write_text(json.dumps(manifest, indent=1))
    os.replace(tmp, manifest_path)
    partial.unlink(missing_ok=True)
    return manifest


class _NoBar:
    def update(self, n):
        pass

    def close(self):
        pass


def _progress(total: int, enabled: bool, initial: int = 0):
    if not enabled:
        return _NoBar()
    from tqdm import tqdm
    return tqdm(total=total, initial=initial, unit="img", desc="rendering", dynamic_ncols=True, smoothing=0.1)


# --------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------
def parse_override(s: str) -> dict:
    """``section.key=value`` (value parsed as YAML) -> nested dict."""
    import yaml

    if "=" not in s:
        raise argparse.ArgumentTypeError(f"--set expects section.key=value, got {s!r}")
    k, v = s.split("=", 1)
    d: dict = {}
    cur = d
    parts = k.strip().split(".")
    for p in parts[:-1]:
        cur = cur.setdefault(p, {})
    cur[parts[-1]] = yaml.safe_load(v)
    return d


def main(argv=None) -> int:
    from offline.sim.randomization import _merge

    ap = argparse.ArgumentParser(prog="python -m offline.sim.datagen", description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", required=True, help="output folder (shards + manifest.json)")
    ap.add_argument("--count", type=int, required=True, help="number of images")
    ap.add_argument("--workers", type=int, default=1, help="processes (one renderer each)")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--config", default=None, help="datagen YAML (default: config/datagen.yaml)")
    ap.add_argument("--set", action="append", default=[], type=parse_override, metavar="SECTION.KEY=VALUE",
                    help="override a config value, e.g. --set render.width=160 --set distractors.enabled=false")
    ap.add_argument("--resume", action="store_true",
                    help="keep complete shards of an interrupted identical run, or extend a dataset of the same "
                         "config and seed")
    ap.add_argument("--overwrite", action="store_true", help="replace an existing dataset in --out")
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)
    overrides: dict = {}
    for o in a.set:
        overrides = _merge(overrides, o)
    try:
        m = generate(a.out, a.count, a.seed, a.workers, a.config, overrides or None, progress=not a.no_progress,
                     resume=a.resume, overwrite=a.overwrite)
    except (ConfigError, FileExistsError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    g = m["generation"]
    print(f"wrote {m['count']} images in {len(m['shards'])} shards to {a.out} "
          f"({g['seconds']:.1f} s, {g['images_per_second']:.1f} img/s, {g['bytes'] / 1e6:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
