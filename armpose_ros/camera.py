"""Calibrated pinhole camera: ROS camera_calibration YAML in, base-frame points to pixels out.

Intrinsics use the file format that ``camera_calibration`` writes and
``camera_info_manager`` reads (``image_width``, ``camera_matrix``,
``distortion_model``, ``distortion_coefficients``, ...).  The camera's pose in the
robot base frame (the extrinsics) is an extra ``extrinsics`` block in the same
file, or a separate file of the same block; ROS tools ignore the extra key.
The camera frame is the optical frame: z forward, x right, y down.
"""
from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import yaml


def quat_to_matrix(xyzw) -> np.ndarray:
    x, y, z, w = np.asarray(xyzw, dtype=float) / np.linalg.norm(xyzw)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> np.ndarray:
    """Pose (4x4, in the parent frame) of an optical frame at ``eye`` looking at ``target``."""
    eye, target, up = (np.asarray(v, dtype=float) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: the view direction is parallel to 'up'")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    T = np.eye(4)
    T[:3, :3] = np.stack([x, y, z], axis=1)
    T[:3, 3] = eye
    return T


@dataclass(frozen=True)
class Projection:
    """Pixels of projected points; ``uv`` is NaN where a point is not in front of the camera."""

    uv: np.ndarray  # (..., 2)
    depth: np.ndarray  # (...,) z in the camera frame, metres
    in_front: np.ndarray  # (...,) bool
    in_image: np.ndarray  # (...,) bool, in front and inside the image


@dataclass(frozen=True)
class CameraModel:
    width: int
    height: int
    K: np.ndarray  # (3, 3)
    D: np.ndarray  # plumb_bob (k1, k2, p1, p2, k3) or empty
    T_base_camera: np.ndarray  # (4, 4) pose of the optical frame in the base frame
    distortion_model: str = "plumb_bob"
    name: str = "camera"
    frame_id: str = "camera_optical_frame"

    def __post_init__(self):
        if self.width <= 0 or self.height <= 0:
            raise ValueError(f"camera image size must be positive, got {self.width}x{self.height}")
        if self.K.shape != (3, 3) or self.K[0, 0] <= 0 or self.K[1, 1] <= 0:
            raise ValueError(f"camera_matrix must be 3x3 with positive focal lengths, got {self.K.tolist()}")
        if self.distortion_model not in ("plumb_bob", "rational_polynomial"):
            raise ValueError(f"unsupported distortion_model '{self.distortion_model}' "
                             "(plumb_bob or rational_polynomial)")
        R = self.T_base_camera[:3, :3]
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-6):
            raise ValueError("camera extrinsic rotation is not orthonormal")

    # --- geometry ---------------------------------------------------------------------
    @property
    def T_camera_base(self) -> np.ndarray:
        R, t = self.T_base_camera[:3, :3], self.T_base_camera[:3, 3]
        T = np.eye(4)
        T[:3, :3] = R.T
        T[:3, 3] = -R.T @ t
        return T

    def to_camera(self, points_base: np.ndarray) -> np.ndarray:
        T = self.T_camera_base
        return np.asarray(points_base) @ T[:3, :3].T + T[:3, 3]

    def distort(self, xn: np.ndarray, yn: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """OpenCV's distortion model on normalized coordinates."""
        d = np.zeros(8)
        d[: min(len(self.D), 8)] = self.D[:8]
        k1, k2, p1, p2, k3, k4, k5, k6 = d
        r2 = xn * xn + yn * yn
        radial = (1 + r2 * (k1 + r2 * (k2 + r2 * k3))) / (1 + r2 * (k4 + r2 * (k5 + r2 * k6)))
        xd = xn * radial + 2 * p1 * xn * yn + p2 * (r2 + 2 * xn * xn)
        yd = yn * radial + p1 * (r2 + 2 * yn * yn) + 2 * p2 * xn * yn
        return xd, yd

    def project(self, points_base: np.ndarray, min_depth: float = 1e-3) -> Projection:
        """Project base-frame points (..., 3).  Points behind the camera get NaN pixels."""
        pc = self.to_camera(points_base)
        z = pc[..., 2]
        in_front = z > min_depth
        with np.errstate(divide="ignore", invalid="ignore"):
            zs = np.where(in_front, z, np.nan)
            xd, yd = self.distort(pc[..., 0] / zs, pc[..., 1] / zs)
        K = self.K
        u = K[0, 0] * xd + K[0, 1] * yd + K[0, 2]
        v = K[1, 1] * yd + K[1, 2]
        uv = np.stack([u, v], axis=-1)
        with np.errstate(invalid="ignore"):
            in_image = in_front & (u >= 0) & (u < self.width) & (v >= 0) & (v < self.height)
        return Projection(uv, z, in_front, in_image)

    def with_pose(self, T_base_camera: np.ndarray) -> CameraModel:
        return replace(self, T_base_camera=np.asarray(T_base_camera, dtype=float))

    # --- (de)serialization --------------------------------------------------------------
    def to_dict(self) -> dict:
        return {
            "image_width": self.width, "image_height": self.height, "camera_name": self.name,
            "camera_matrix": {"rows": 3, "cols": 3, "data": self.K.ravel().tolist()},
            "distortion_model": self.distortion_model,
            "distortion_coefficients": {"rows": 1, "cols": len(self.D), "data": self.D.tolist()},
            "extrinsics": {"frame_id": self.frame_id, "T_base_camera": self.T_base_camera.tolist()},
        }

    @staticmethod
    def from_dict(d: dict, extrinsics: dict | None = None, source: str = "camera config") -> CameraModel:
        try:
            K = _matrix(d["camera_matrix"], (3, 3))
            dist = d.get("distortion_coefficients") or {"data": []}
            D = np.asarray(dist["data"], dtype=float)
            ext = extrinsics if extrinsics is not None else d.get("extrinsics")
            if ext is None:
                raise KeyError("extrinsics")
            return CameraModel(int(d["image_width"]), int(d["image_height"]), K, D, _extrinsics(ext),
                               d.get("distortion_model", "plumb_bob"), d.get("camera_name", "camera"),
                               (ext or {}).get("frame_id", "camera_optical_frame"))
        except KeyError as e:
            raise ValueError(f"{source}: missing key {e}") from e
        except (TypeError, ValueError) as e:
            raise ValueError(f"{source}: {e}") from e

    @staticmethod
    def from_yaml(path, extrinsics_path=None) -> CameraModel:
        """Read a camera_calibration YAML; extrinsics from its ``extrinsics`` block or another file."""
        path = Path(path)
        if not path.is_file():
            raise FileNotFoundError(f"camera config not found: {path}")
        try:
            d = yaml.safe_load(path.read_text())
        except yaml.YAMLError as e:
            raise ValueError(f"camera config {path} is not valid YAML: {e}") from e
        if not isinstance(d, dict):
            raise ValueError(f"camera config {path} must be a mapping")
        ext = None
        if extrinsics_path is not None:
            e = yaml.safe_load(Path(extrinsics_path).read_text())
            ext = e.get("extrinsics", e) if isinstance(e, dict) else None
        return CameraModel.from_dict(d, ext, source=str(path))


def _matrix(block, shape) -> np.ndarray:
    data = np.asarray(block["data"], dtype=float)
    if data.size != shape[0] * shape[1]:
        raise ValueError(f"matrix needs {shape[0] * shape[1]} values, got {data.size}")
    return data.reshape(shape)


def _extrinsics(ext: dict) -> np.ndarray:
    """Camera pose in the base frame: ``T_base_camera`` (4x4), translation + rotation_xyzw, or look_at."""
    if "T_base_camera" in ext:
        T = np.asarray(ext["T_base_camera"], dtype=float)
        if T.shape != (4, 4):
            raise ValueError("extrinsics.T_base_camera must be 4x4")
        return T
    if "look_at" in ext:
        la = ext["look_at"]
        return look_at(la["eye"], la["target"], la.get("up", (0, 0, 1)))
    if "translation" in ext and "rotation_xyzw" in ext:
        T = np.eye(4)
        T[:3, :3] = quat_to_matrix(ext["rotation_xyzw"])
        T[:3, 3] = np.asarray(ext["translation"], dtype=float)
        return T
    raise ValueError("extrinsics need T_base_camera, look_at {eye, target}, or translation + rotation_xyzw")
