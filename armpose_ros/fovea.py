"""The wrist fovea: a second, finer look at the wrist (beyond the paper).

Why: the perspective generator sees the whole workspace at 128 x 128, about 18 mm per input
pixel at the arm's distance, while the wrist keypoints lie 30-70 mm from the axes of joints
4-6.  A 2-3 px error there leaves those angles unobservable (run v2: joints 4-6 at chance,
also with joints 1-3 set to the truth).  The fovea re-samples the *full-resolution* camera
image around the wrist with a virtual camera that shares the real camera's centre and looks
at the wrist ("anchor"), so it is an exact pinhole view (a rotation homography of the
image), and a second network reads the wrist keypoints there at ~3x the resolution.

Geometry (all in the calibrated camera's optical frame):

- ``anchor`` A: where the fovea looks; at run time the centroid of the first stage's
  predicted wrist keypoints.
- ``R`` (camera <- fovea): z along A, x as close to the camera's x as possible (upright).
- ``z0 = |A|``; the fovea's focal length ``f = (size / 2) * z0 / half_width_m``, so the fovea
  always spans +-half_width_m metres at the anchor (scale-normalized: the wrist looks the same
  size at any distance).  Principal point at the image centre, ``(size - 1) / 2``.
- The second network outputs, per wrist keypoint, its fovea pixel (u, v) and depth offset
  ``dz`` (metres) from the keypoints' centroid; with the anchor at the first stage's centroid
  that centroid's depth is ``z0``, so :meth:`FoveaView.lift` (z = z0 + dz) turns them back into
  camera-frame points.  The depth of the wrist as a whole thus stays the first stage's (the
  fovea sees it only as a few per cent of scale); its shape, which sets joints 4-6, is the
  fovea's.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import CameraModel


@dataclass(frozen=True)
class FoveaSpec:
    """What the fovea is: its size (px), metric half width at the anchor, and the links it refines."""

    size: int = 96
    half_width_m: float = 0.32
    links: tuple[str, ...] = ("link_5", "link_6")

    def __post_init__(self):
        if self.size < 8 or self.half_width_m <= 0 or not self.links:
            raise ValueError(f"bad fovea spec: size {self.size}, half_width_m {self.half_width_m}, links {self.links}")

    @property
    def centre(self) -> float:
        """The principal point's coordinate (both axes), px."""
        return (self.size - 1) / 2

    def focal(self, z0):
        """Focal length (px) of the fovea anchored at distance ``z0`` (m, scalar or array): +-half_width_m there."""
        return self.size / 2 * z0 / self.half_width_m

    def to_dict(self) -> dict:
        return {"size": self.size, "half_width_m": self.half_width_m, "links": list(self.links)}

    @staticmethod
    def from_dict(d: dict) -> FoveaSpec:
        return FoveaSpec(int(d["size"]), float(d["half_width_m"]), tuple(d["links"]))


def fovea_rotation(anchor) -> np.ndarray:
    """R (3, 3), camera <- fovea: the fovea's z axis points at ``anchor``, its x axis stays level with the camera's."""
    a = np.asarray(anchor, dtype=float)
    z = a / np.linalg.norm(a)
    x = np.array([1.0, 0.0, 0.0]) - z[0] * z
    n = np.linalg.norm(x)
    if n < 1e-6:  # looking along the camera's x axis: impossible for a point in front of it
        raise ValueError(f"fovea anchor {a.tolist()} is not in front of the camera")
    x /= n
    return np.stack([x, np.cross(z, x), z], axis=1)


@dataclass(frozen=True)
class FoveaView:
    """One fovea: ``R`` camera <- fovea, ``z0`` anchor distance (m), ``K`` its intrinsics."""

    R: np.ndarray
    z0: float
    K: np.ndarray

    @staticmethod
    def at(spec: FoveaSpec, anchor) -> FoveaView:
        a = np.asarray(anchor, dtype=float)
        if a.shape != (3,) or not np.all(np.isfinite(a)) or a[2] <= 0.05:
            raise ValueError(f"fovea anchor must be a finite point in front of the camera, got {a.tolist()}")
        z0 = float(np.linalg.norm(a))
        f, c = spec.focal(z0), spec.centre
        return FoveaView(fovea_rotation(a), z0, np.array([[f, 0.0, c], [0.0, f, c], [0.0, 0.0, 1.0]]))

    def project(self, X_cam) -> tuple[np.ndarray, np.ndarray]:
        """Camera-frame points (..., 3) -> fovea pixels (..., 2) and depth offsets dz (...,) (m)."""
        Xf = np.asarray(X_cam, dtype=float) @ self.R  # R^T X
        z = Xf[..., 2]
        K = self.K
        uv = np.stack([K[0, 0] * Xf[..., 0] / z + K[0, 2], K[1, 1] * Xf[..., 1] / z + K[1, 2]], axis=-1)
        return uv, z - self.z0

    def lift(self, uv, dz) -> np.ndarray:
        """Fovea pixels (..., 2) and depth offsets (...,) -> camera-frame points (..., 3)."""
        uv, z = np.asarray(uv, dtype=float), self.z0 + np.asarray(dz, dtype=float)
        K = self.K
        Xf = np.stack([(uv[..., 0] - K[0, 2]) / K[0, 0] * z, (uv[..., 1] - K[1, 2]) / K[1, 1] * z, z], axis=-1)
        return Xf @ self.R.T

    def rays(self, size: int) -> np.ndarray:
        """Unit-depth rays of the fovea's pixel centres, in the camera frame: (size, size, 3)."""
        c = np.arange(size, dtype=float)
        K = self.K
        x = (c - K[0, 2]) / K[0, 0]
        y = (c - K[1, 2]) / K[1, 1]
        d = np.stack(np.broadcast_arrays(x[None, :], y[:, None], np.ones((size, size))), axis=-1)
        return d @ self.R.T

    def camera(self, full: CameraModel, size: int, supersample: int = 1) -> CameraModel:
        """The fovea as a pinhole :class:`CameraModel` in the base frame (for rendering it), ``supersample`` x finer."""
        from dataclasses import replace

        s = int(supersample)
        K = self.K.copy()
        K[:2, :2] *= s
        K[:2, 2] = (K[:2, 2] + 0.5) * s - 0.5
        T = np.asarray(full.T_base_camera, dtype=float).copy()
        T[:3, :3] = T[:3, :3] @ self.R
        return replace(full, width=size * s, height=size * s, K=K, D=np.zeros(0), T_base_camera=T)


def fovea_maps(camera: CameraModel, view: FoveaView, size: int) -> tuple[np.ndarray, np.ndarray]:
    """Where each fovea pixel centre falls in the camera image (through its distortion): two (size, size) float32
    maps for ``cv2.remap``; NaN-free, with -1 for rays behind the camera."""
    d = view.rays(size)
    z = d[..., 2]
    ok = z > 1e-6
    zs = np.where(ok, z, 1.0)
    xd, yd = camera.distort(d[..., 0] / zs, d[..., 1] / zs)
    K = camera.K
    u = K[0, 0] * xd + K[0, 1] * yd + K[0, 2]
    v = K[1, 1] * yd + K[1, 2]
    u = np.where(ok, u, -1e4).astype(np.float32)
    v = np.where(ok, v, -1e4).astype(np.float32)
    return u, v


def outside_mask(camera: CameraModel, view: FoveaView, size: int, maps=None) -> np.ndarray | None:
    """(size, size) bool of fovea pixels that fall outside the real image (sampled as zeros), or None;
    ``maps``: :func:`fovea_maps` if already computed."""
    u, v = fovea_maps(camera, view, size) if maps is None else maps
    out = (u < -0.5) | (v < -0.5) | (u > camera.width - 0.5) | (v > camera.height - 0.5)
    return out if out.any() else None


def sample_fovea(image: np.ndarray, camera: CameraModel, view: FoveaView, size: int) -> np.ndarray:
    """The fovea image (size, size, C) uint8 from the full camera image, bilinear, zeros outside the image.

    The fovea's pixels are ~1-1.5 camera pixels at the arm's distances, so bilinear sampling
    loses little; it is what the training's renders are matched to.
    """
    import cv2

    u, v = fovea_maps(camera, view, size)
    out = cv2.remap(image, u, v, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    m = outside_mask(camera, view, size, maps=(u, v))
    if m is not None:
        out[m] = 0
    return out


__all__ = ["FoveaSpec", "FoveaView", "fovea_rotation", "fovea_maps", "outside_mask", "sample_fovea"]
