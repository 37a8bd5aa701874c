"""From a camera image to the network input: a fixed crop around the workspace, resized.

The arm fills only part of a full frame, so the network sees a square crop
around the projection of the robot's workspace.  The crop depends only on the
camera calibration; it is written into the model metadata so the runtime
reproduces it exactly.  The renderer renders the crop directly with
:func:`crop_intrinsics`, which is the same pinhole camera restricted and scaled.
"""
from __future__ import annotations

import numpy as np

from .camera import CameraModel


def workspace_crop(camera: CameraModel, center=(0.0, 0.0, 0.40), radius: float = 1.05,
                   floor_z: float = 0.0, margin: float = 0.04, n: int = 4000) -> tuple[int, int, int, int]:
    """Square ``[x0, y0, w, h]`` (pixels) bounding the projection of the reachable workspace.

    The workspace is a ball of ``radius`` around the shoulder, cut at the floor.  The
    crop may extend past the image border (the runtime pads with zeros).
    """
    rng = np.random.default_rng(0)
    d = rng.normal(size=(n, 3))
    P = np.asarray(center) + radius * d / np.linalg.norm(d, axis=1, keepdims=True)
    P[:, 2] = np.maximum(P[:, 2], floor_z)
    pr = camera.project(P)
    if not pr.in_front.all():
        raise ValueError("the camera is inside or beside the robot workspace; it must see it from outside")
    uv = pr.uv
    lo, hi = uv.min(0), uv.max(0)
    size = (hi - lo).max() * (1 + 2 * margin)
    c = (lo + hi) / 2
    x0, y0 = np.floor(c - size / 2).astype(int)
    s = int(np.ceil(size))
    return int(x0), int(y0), s, s


def crop_intrinsics(K: np.ndarray, crop, out_size: tuple[int, int]) -> np.ndarray:
    """Intrinsics of the image that results from cropping ``crop`` and resizing to ``out_size`` (w, h)."""
    x0, y0, w, h = crop
    sx, sy = out_size[0] / w, out_size[1] / h
    S = np.array([[sx, 0, 0], [0, sy, 0], [0, 0, 1.0]])
    T = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1.0]])
    # pixel centres: u' + 0.5 = s (u + 0.5 - x0)
    Kc = S @ T @ K
    Kc[0, 2] += 0.5 * sx - 0.5
    Kc[1, 2] += 0.5 * sy - 0.5
    return Kc


def crop_camera(camera: CameraModel, crop, out_size: tuple[int, int]) -> CameraModel:
    from dataclasses import replace
    return replace(camera, width=int(out_size[0]), height=int(out_size[1]),
                   K=crop_intrinsics(camera.K, crop, out_size))


def crop_and_resize(image: np.ndarray, crop, out_size: tuple[int, int]) -> np.ndarray:
    """Crop (zero padding outside the image) and resize with area averaging, uint8 HxWxC."""
    import cv2

    x0, y0, w, h = crop
    H, W = image.shape[:2]
    if x0 >= 0 and y0 >= 0 and x0 + w <= W and y0 + h <= H:
        patch = image[y0:y0 + h, x0:x0 + w]
    else:
        patch = np.zeros((h, w) + image.shape[2:], dtype=image.dtype)
        sx0, sy0, sx1, sy1 = max(x0, 0), max(y0, 0), min(x0 + w, W), min(y0 + h, H)
        if sx1 > sx0 and sy1 > sy0:
            patch[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0] = image[sy0:sy1, sx0:sx1]
    return cv2.resize(patch, out_size, interpolation=cv2.INTER_AREA)


def normalize(image_rgb: np.ndarray, mean, std) -> np.ndarray:
    """uint8 (H, W, 3) or (B, H, W, 3) RGB -> float32 NCHW normalized: (x / 255 - mean) / std.

    The channels are moved first, on the uint8 image, then the arithmetic runs in place: the same float32 operations
    in the same order as the training's (so the same values), with one float array instead of four."""
    u = np.moveaxis(np.asarray(image_rgb), -1, -3)
    x = np.ascontiguousarray(u[None] if u.ndim == 3 else u, dtype=np.float32)
    x *= 1.0 / 255.0
    x -= np.asarray(mean, np.float32)[:, None, None]
    x /= np.asarray(std, np.float32)[:, None, None]
    return x
