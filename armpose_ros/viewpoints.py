"""Viewpoint transforms ``T_V`` of eq. (3): virtual cameras on a sphere around the base.

The perspective generator predicts the arm's cloud as seen from each of n such
viewpoints; the pose estimator brings the n predictions back to the base frame
with ``T_V^-1`` and averages them into ``P_predict``.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from .camera import look_at


@dataclass(frozen=True)
class Viewpoint:
    """A virtual camera at azimuth / polar angle (rad) and radius (m) around ``center``."""

    azimuth: float
    polar: float
    radius: float
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)

    def __post_init__(self):
        if self.radius <= 0:
            raise ValueError(f"viewpoint radius must be positive, got {self.radius}")
        if not 0.0 < self.polar < np.pi:
            raise ValueError(f"viewpoint polar angle must be in (0, pi), got {self.polar}")

    @property
    def T_V(self) -> np.ndarray:
        """Base frame -> viewpoint frame (``cT0`` in eq. 3)."""
        c = np.asarray(self.center, dtype=float)
        eye = c + self.radius * np.array([np.sin(self.polar) * np.cos(self.azimuth),
                                          np.sin(self.polar) * np.sin(self.azimuth),
                                          np.cos(self.polar)])
        return np.linalg.inv(look_at(eye, c))

    def to_dict(self) -> dict:
        return {"azimuth": self.azimuth, "polar": self.polar, "radius": self.radius, "center": list(self.center)}

    @staticmethod
    def from_dict(d: dict) -> Viewpoint:
        return Viewpoint(float(d["azimuth"]), float(d["polar"]), float(d["radius"]), tuple(d.get("center", (0, 0, 0))))


def default_viewpoints(n: int = 4, polar_deg: float = 60.0, radius: float = 2.0,
                       center=(0.0, 0.0, 0.0)) -> list[Viewpoint]:
    """n viewpoints evenly spaced in azimuth at one polar angle (the paper uses n = 4)."""
    if n < 1:
        raise ValueError("need at least one viewpoint")
    return [Viewpoint(2 * np.pi * k / n, np.radians(polar_deg), radius, tuple(center)) for k in range(n)]


def stack_T_V(viewpoints: list[Viewpoint]) -> np.ndarray:
    return np.stack([v.T_V for v in viewpoints])


def to_viewpoints(P: np.ndarray, T_V: np.ndarray) -> np.ndarray:
    """Base-frame clouds (..., m, 3) -> (..., n, m, 3) in each of the n viewpoint frames."""
    R, t = T_V[:, :3, :3], T_V[:, :3, 3]
    return np.einsum("nij,...mj->...nmi", R, P) + t[:, None, :]


def from_viewpoints(P_views: np.ndarray, T_V: np.ndarray) -> np.ndarray:
    """Inverse of :func:`to_viewpoints`: (..., n, m, 3) -> (..., n, m, 3) in the base frame."""
    R, t = T_V[:, :3, :3], T_V[:, :3, 3]
    return np.einsum("nji,...nmj->...nmi", R, P_views - t[:, None, :])
