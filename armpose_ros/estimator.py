"""The estimator core: one RGB camera image in, joint angles with per-joint confidence out.

Pure Python (numpy, onnxruntime, scipy), no rclpy.  One frame goes through

1. **preprocess**: the fixed workspace crop, resize and normalization of the model metadata;
2. **onnx**: the perspective generator, n clouds in the viewpoint frames;
3. **fovea** (when the model has one): the wrist keypoints read again in a full-resolution view
   of the wrist (:mod:`armpose_ros.fovea`); with ``overlap_fovea``, while the wrist stands still, read
   in a worker thread at the previous frame's anchor during step 2 (two networks on two cores) and
   kept only if this frame's first stage agrees within ``OVERLAP_TOLERANCE_M``;
4. **fit**: :class:`armpose_ros.fitting.PoseFitter` (average the views into ``P_predict``, the
   paper's joint-by-joint estimator, the optimizer that drops false points, and, in ``refine``
   mode, a robust joint least squares), giving angles, confidence and the kept points.

Each stage is timed.  :meth:`Estimator.load` checks that the model files exist, belong to
the expected robot (joint names, robot name) and were trained for the configured camera;
it raises :class:`ModelError` with the reason otherwise.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .camera import CameraModel
from .inference import ModelFiles, PerspectiveGeneratorRuntime
from .kinematics import wrap_angle
from .metadata import ModelMetadata

# how far (m) the first stage's wrist may have moved since the previous frame for the fovea read at the previous
# frame's anchor to be kept: a third of the anchor error the fovea is trained with (about 3 cm across the view,
# 6 cm in depth), so an overlapped read sees what the sequential one would
OVERLAP_TOLERANCE_M = 0.01


class ModelError(RuntimeError):
    """The model cannot be used (missing, unreadable, for another robot or camera)."""


@dataclass
class Estimate:
    """The estimator's answer for one image; angles in rad, points in m in the base frame."""

    q: np.ndarray  # (dof,)
    confidence: np.ndarray  # (dof,) in [0, 1]
    kept: np.ndarray  # (m,) bool, points the optimizer kept
    points: np.ndarray  # (m, 3) P_predict, the averaged predicted cloud
    residual: np.ndarray | None = None  # (m,) m
    stamp: float | None = None  # the image stamp it belongs to (s), passed through
    timings: dict[str, float] = field(default_factory=dict)  # stage -> seconds
    iterations: int = 0
    mode: str = ""
    fovea_overlapped: bool = False  # the fovea was read beside the first stage, at the previous frame's anchor
    cost: float = float("nan")  # the fit's robust cost over every usable point (FitResult.cost)


@dataclass(frozen=True)
class Seeded:
    """The image's verdict on an encoder reading: the same cloud fitted from the encoder's pose (the refinement on
    the blind fit's kept points, :meth:`Estimator.seeded`).  ``discrepancy`` = wrap(q - encoder) (dof,) rad (the
    monitor's sign), NaN where the encoder had no value; ``sigma`` (dof,) rad, the fit's calibrated standard
    deviation at q.  ``cost``: the fit's robust cost on the cloud (``FitResult.cost``), beside the blind fit's
    ``Estimate.cost`` and its image twins' ``twin_costs`` (:meth:`Estimator.twin_costs`): whether the encoder's basin
    explains the image as well as the blind reading does."""

    q: np.ndarray
    discrepancy: np.ndarray
    sigma: np.ndarray
    confidence: np.ndarray
    cost: float = float("nan")


@dataclass(frozen=True)
class FirstStage:
    """What :meth:`Estimator.first_stage` gives :meth:`Estimator.second_stage`."""

    image: np.ndarray  # (H, W, 3) uint8 RGB, the camera image (the fovea reads it again)
    P: np.ndarray  # (m, 3) P_predict of the perspective generator, base frame (m)
    timings: dict[str, float]  # preprocess, onnx (s)
    average_s: float = 0.0  # averaging the views (s), counted in the fit's time


@dataclass(frozen=True)
class CameraTolerance:
    focal_rel: float = 0.01  # relative focal length difference
    center_px: float = 2.0  # principal point difference
    position_m: float = 0.01  # camera position difference
    angle_deg: float = 0.5  # camera orientation difference


def camera_mismatch(trained: CameraModel, configured: CameraModel, tol: CameraTolerance = CameraTolerance()) -> str:
    """'' when the configured camera is the one the model was trained for, else why not."""
    if (trained.width, trained.height) != (configured.width, configured.height):
        return (f"the camera config is {configured.width}x{configured.height}, but the model was trained for "
                f"{trained.width}x{trained.height}")
    Kt, Kc = trained.K, configured.K
    if np.abs(np.diag(Kc)[:2] / np.diag(Kt)[:2] - 1).max() > tol.focal_rel:
        return f"the camera focal lengths {np.diag(Kc)[:2].tolist()} differ from the model's {np.diag(Kt)[:2].tolist()}"
    if np.abs(Kc[:2, 2] - Kt[:2, 2]).max() > tol.center_px:
        return f"the camera principal point {Kc[:2, 2].tolist()} differs from the model's {Kt[:2, 2].tolist()}"
    Tt, Tc = trained.T_base_camera, configured.T_base_camera
    dp = float(np.linalg.norm(Tt[:3, 3] - Tc[:3, 3]))
    if dp > tol.position_m:
        return f"the camera is {dp * 100:.1f} cm away from where the model was trained for it (retrain or recalibrate)"
    cos = (np.trace(Tt[:3, :3].T @ Tc[:3, :3]) - 1) / 2
    ang = float(np.degrees(np.arccos(np.clip(cos, -1, 1))))
    if ang > tol.angle_deg:
        return f"the camera is rotated {ang:.2f} deg from the model's training camera (retrain or recalibrate)"
    return ""


class Estimator:
    """Image -> :class:`Estimate`.  Build with :meth:`load`, or from a runtime (and a fitter)."""

    def __init__(self, runtime: PerspectiveGeneratorRuntime, fitter=None, fit_mode: str = "refine",
                 track: bool = True, overlap_fovea: bool = False, overlap_tolerance_m: float = OVERLAP_TOLERANCE_M):
        self.runtime = runtime
        md = runtime.metadata
        self.metadata: ModelMetadata = md
        if fitter is None:
            from .fitting import PoseFitter

            fitter = PoseFitter(md.robot, md.keypoints.P_initial, md.keypoints.labels, T_V=md.T_V, mode=fit_mode,
                                allow_unobserved=True, sigma_scale=md.sigma_scale(fit_mode))
        self.fitter = fitter
        self.track = track  # resolve the periodic joints (a4, a6) nearest the previous estimate
        self._q_prev: np.ndarray | None = None
        self._T_V = md.T_V
        # the fovea read beside the first stage, at the previous frame's anchor (see estimate)
        self.overlap_fovea = bool(overlap_fovea)
        self.overlap_tolerance_m = float(overlap_tolerance_m)
        self._anchor_prev: np.ndarray | None = None  # the previous frame's fovea anchor (camera frame, m)
        self._anchor_still = False  # it moved less than overlap_tolerance_m from the frame before
        self._pool = None

    # --- what the node needs to know -------------------------------------------------
    @property
    def robot(self):
        return self.metadata.robot

    @property
    def camera(self) -> CameraModel:
        return self.metadata.camera

    @property
    def joint_names(self) -> list[str]:
        return list(self.metadata.robot.joint_names)

    @property
    def model_name(self) -> str:
        return self.metadata.name

    @property
    def image_size(self) -> tuple[int, int]:
        return (self.camera.width, self.camera.height)

    @staticmethod
    def load(onnx_path, threads: int = 1, fit_mode: str = "refine", joint_names=None, robot_name: str = "",
             camera: CameraModel | None = None, camera_tolerance: CameraTolerance = CameraTolerance(),
             overlap_fovea: bool = False) -> Estimator:
        """Load ``<name>.onnx`` + ``<name>.json`` and check them; raises :class:`ModelError` with the reason."""
        files = ModelFiles.beside(Path(onnx_path))
        if not files.onnx.is_file():
            raise ModelError(f"model file not found: {files.onnx}")
        try:
            md = ModelMetadata.load(files.metadata)
        except (OSError, ValueError) as e:
            raise ModelError(f"model metadata unusable: {e}") from e
        if joint_names is not None and list(md.robot.joint_names) != list(joint_names):
            raise ModelError(f"model {files.onnx.name} is for another robot: its joints are "
                             f"{md.robot.joint_names}, expected {list(joint_names)}")
        if robot_name and md.robot.name != robot_name:
            raise ModelError(f"model {files.onnx.name} is for robot '{md.robot.name}', expected '{robot_name}'")
        if camera is not None:
            why = camera_mismatch(md.camera, camera, camera_tolerance)
            if why:
                raise ModelError(f"model {files.onnx.name} does not fit the configured camera: {why}")
        try:
            runtime = PerspectiveGeneratorRuntime(files.onnx, metadata=md, threads=threads)
        except (OSError, ValueError) as e:
            raise ModelError(str(e)) from e
        try:
            return Estimator(runtime, fit_mode=fit_mode, overlap_fovea=overlap_fovea)
        except ValueError as e:
            raise ModelError(f"model {files.onnx.name}: keypoints unusable for fitting: {e}") from e

    def warm_up(self) -> float:
        """Fit the model's home cloud once, so that the first camera frame does not wait for the fit's kernels to be
        compiled (numba, on the first start after an install: :func:`armpose_ros.fitting.warm_up`); seconds taken."""
        t0 = time.perf_counter()
        self.fitter.fit(np.asarray(self.metadata.keypoints.P_initial, dtype=float))
        return time.perf_counter() - t0

    # --- one frame -------------------------------------------------------------------
    def estimate(self, image_rgb: np.ndarray, stamp: float | None = None) -> Estimate:
        """Full camera image (H, W, 3) uint8 RGB -> :class:`Estimate`; ``ValueError`` on a bad image."""
        t0 = time.perf_counter()
        x = self.runtime.preprocess(image_rgb)
        t_pre = time.perf_counter() - t0
        fovea = getattr(self.runtime, "fovea", None)  # a runtime without a second stage (or a test double)
        ahead = None
        if fovea is not None and self.overlap_fovea and self.track and self._anchor_still:
            # the wrist stood (nearly) still at the last frame: read the fovea where the previous frame's first stage
            # put it, on the other core, while the first stage runs; kept if this frame's first stage puts the wrist
            # within overlap_tolerance_m of there, else read again (so a moving wrist costs no wasted reads)
            ahead = self._executor().submit(fovea.read, [image_rgb], self._anchor_prev[None])
        return self.second_stage(self._generate(image_rgb, x, t_pre), stamp, ahead)

    def first_stage(self, image_rgb: np.ndarray) -> FirstStage:
        """Preprocess and the perspective generator: the image's ``P_predict`` before the fovea.  Keeps no state, so
        the node can run it for the next frame while :meth:`second_stage` finishes this one."""
        t0 = time.perf_counter()
        x = self.runtime.preprocess(image_rgb)
        return self._generate(image_rgb, x, time.perf_counter() - t0)

    def _generate(self, image_rgb, x, t_pre: float) -> FirstStage:
        t1 = time.perf_counter()
        clouds = self.runtime.run(x)[0]  # (n, m, 3) in the viewpoint frames
        t2 = time.perf_counter()
        P = self.fitter.average_views(clouds, self._T_V)
        return FirstStage(image_rgb, P, {"preprocess": t_pre, "onnx": t2 - t1}, time.perf_counter() - t2)

    def second_stage(self, first: FirstStage, stamp: float | None = None, ahead=None) -> Estimate:
        """The fovea (when the model has one) and the fit of a :meth:`first_stage`; frames in order (it tracks the
        previous estimate).  ``ahead``: a fovea read already running at the previous frame's anchor."""
        image_rgb, P = first.image, np.array(first.P, dtype=float, copy=True)
        t_f = time.perf_counter()
        fovea = getattr(self.runtime, "fovea", None)
        overlapped = False
        if fovea is not None:
            A = fovea.anchors(P[None])
            prev = self._anchor_prev
            still = prev is not None and np.linalg.norm(A[0] - prev) <= self.overlap_tolerance_m
            if ahead is not None and still:
                X, overlapped = ahead.result()[0], True
            else:  # first frame, or the wrist moved: read it where this frame's first stage puts it
                if ahead is not None:
                    ahead.result()
                X = fovea.read([image_rgb], A)[0]
            P[fovea.index] = X[0]
            self._anchor_still, self._anchor_prev = bool(still), A[0]
        t_fovea = time.perf_counter() - t_f
        t2 = time.perf_counter()
        mask = np.isfinite(P).all(axis=1)
        q_ref = self._q_prev if (self.track and self._q_prev is not None) else None
        res = self.fitter.fit(P, mask=None if mask.all() else mask, q_ref=q_ref)
        t3 = time.perf_counter()
        q = self._continuous(np.asarray(res.q, dtype=float))
        self._q_prev = q
        return Estimate(q=q, confidence=np.asarray(res.confidence, dtype=float), kept=np.asarray(res.kept, bool),
                        points=P, residual=np.asarray(res.residual), stamp=stamp,
                        timings={**first.timings, "fovea": t_fovea, "fit": t3 - t2 + first.average_s},
                        fovea_overlapped=overlapped, cost=res.cost,
                        iterations=int(res.iterations), mode=str(res.mode))

    def seeded(self, est: Estimate, encoder) -> Seeded | None:
        """Fit ``est``'s cloud again, started at the ``encoder`` pose (dof,) rad (NaN entries: the blind estimate there)
        with the blind fit's kept points: the refinement descends into the basin the image supports near the encoder,
        so a wrong encoder is left behind by as much as it is wrong (not self-fulfilling: see the fitting module).
        None when the encoder has no value at all."""
        enc = np.asarray(encoder, dtype=float).reshape(-1)
        have = np.isfinite(enc)
        if not have.any():
            return None
        start = np.where(have, enc, np.asarray(est.q, dtype=float))
        P = np.asarray(est.points, dtype=float)
        mask = np.isfinite(P).all(axis=1)
        res = self.fitter.fit(P, mask=None if mask.all() else mask, q_ref=start, q_init=start,
                              kept=np.asarray(est.kept, bool) & mask)
        d = np.where(have, wrap_angle(np.asarray(res.q, dtype=float) - enc), np.nan)
        return Seeded(np.asarray(res.q, dtype=float), d, np.asarray(res.sigma_q, dtype=float),
                      np.asarray(res.confidence, dtype=float), cost=res.cost)

    def twin_costs(self, est: Estimate) -> np.ndarray:
        """The robust cost of each image twin of ``est.q`` (``RobotModel.image_twins``: the wrist flip, the
        shoulder's near-twin, both: (3,)) on ``est``'s cloud, in that order (NaN for a twin outside the joint
        limits): the image's own say between poses the nearest-to-the-encoder rule treats as equal (the
        shoulder's near-twin changes thousands of silhouette pixels)."""
        twins = self.robot.image_twin_slots(np.asarray(est.q, dtype=float))
        out = np.full(3, np.nan)
        ok = [k for k, tw in enumerate(twins) if tw is not None]
        if ok:
            P = np.asarray(est.points, dtype=float)
            out[ok] = self.fitter.costs(np.stack([twins[k] for k in ok]), P, np.isfinite(P).all(axis=1))
        return out

    def _continuous(self, q: np.ndarray) -> np.ndarray:
        """With tracking, of the pose and its wrist twin (``RobotModel.wrist_flip``, the same image) the one nearer
        the previous estimate, so the published wrist does not jump between the two."""
        robot = self.metadata.robot
        if not (self.track and self._q_prev is not None and robot.has_wrist_flip):
            return q
        tw = robot.wrist_flip(q)
        if tw is None:
            return q
        d = np.abs(wrap_angle(q - self._q_prev))[3:].max()
        return tw if np.abs(wrap_angle(tw - self._q_prev))[3:].max() < d else q

    def _executor(self):
        if self._pool is None:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="armpose_fovea")
        return self._pool

    def reset(self) -> None:
        self._q_prev = None
        self._anchor_prev, self._anchor_still = None, False

    def close(self) -> None:
        """Stop the fovea's worker thread (overlap_fovea); the estimator still works, sequentially, after."""
        self.overlap_fovea = False
        pool, self._pool = self._pool, None
        if pool is not None:
            pool.shutdown(wait=True)
