"""Serial-chain kinematics of a robot arm, vectorized over a batch of poses.

The chain is what the URDF says (origins, axes, limits), held in plain numpy so
that the runtime reads it from the model metadata and never needs the URDF,
meshes or any robotics library.  Link frames follow the paper's eq. (1)-(2):
``T_P,n = 0T1 ... n-1Tn``; ``pose_points`` applies them to the home cloud
``P_initial`` to give ``P_ref``.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


def rpy_matrix(rpy) -> np.ndarray:
    """URDF fixed-axis roll-pitch-yaw: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = np.cos(r), np.sin(r), np.cos(p), np.sin(p), np.cos(y), np.sin(y)
    return np.array([
        [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
        [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
        [-sp, cp * sr, cp * cr],
    ])


def homogeneous(R: np.ndarray, t) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t
    return T


def axis_angle_matrix(axis: np.ndarray, angle: np.ndarray) -> np.ndarray:
    """Rodrigues' formula for a unit ``axis`` (3,) and a batch of angles (B,) -> (B, 3, 3)."""
    angle = np.asarray(angle, dtype=float)
    x, y, z = axis
    c, s = np.cos(angle), np.sin(angle)
    C = 1.0 - c
    R = np.empty(angle.shape + (3, 3))
    R[..., 0, 0] = c + x * x * C
    R[..., 0, 1] = x * y * C - z * s
    R[..., 0, 2] = x * z * C + y * s
    R[..., 1, 0] = y * x * C + z * s
    R[..., 1, 1] = c + y * y * C
    R[..., 1, 2] = y * z * C - x * s
    R[..., 2, 0] = z * x * C - y * s
    R[..., 2, 1] = z * y * C + x * s
    R[..., 2, 2] = c + z * z * C
    return R


def wrap_angle(a):
    """Wrap to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2.0 * np.pi) - np.pi


TWIN_LIMIT_TOLERANCE = float(np.radians(10.0))  # an image twin this far outside a joint limit is put on it


@dataclass(frozen=True)
class Joint:
    """One URDF joint: ``T_parent_child(q) = T_origin @ Rot(axis, q)``."""

    name: str
    parent: str
    child: str
    type: str  # "revolute" or "fixed"
    origin: np.ndarray  # (4, 4)
    axis: np.ndarray = field(default_factory=lambda: np.array([0.0, 0.0, 1.0]))
    lower: float = -np.pi
    upper: float = np.pi
    velocity: float = 0.0

    def to_dict(self) -> dict:
        return {
            "name": self.name, "parent": self.parent, "child": self.child, "type": self.type,
            "origin": self.origin.tolist(), "axis": self.axis.tolist(),
            "lower": self.lower, "upper": self.upper, "velocity": self.velocity,
        }

    @staticmethod
    def from_dict(d: dict) -> Joint:
        return Joint(d["name"], d["parent"], d["child"], d["type"],
                     np.asarray(d["origin"], dtype=float), np.asarray(d["axis"], dtype=float),
                     float(d["lower"]), float(d["upper"]), float(d.get("velocity", 0.0)))


class RobotModel:
    """A serial chain of revolute and fixed joints, rooted at ``base_link``.

    ``links`` are in chain order; ``link_index`` maps names to indices.  The
    actuated joints (``joint_names``) are the revolute ones in chain order.
    """

    def __init__(self, name: str, joints: list[Joint], root: str = "base_link"):
        self.name = name
        self.root = root
        self.joints = self._order(joints, root)
        self.links = [root] + [j.child for j in self.joints]
        self.link_index = {n: i for i, n in enumerate(self.links)}
        self.parent_index = np.array([-1] + [self.link_index[j.parent] for j in self.joints])
        self.revolute = [j for j in self.joints if j.type == "revolute"]
        self.joint_names = [j.name for j in self.revolute]
        self.lower = np.array([j.lower for j in self.revolute])
        self.upper = np.array([j.upper for j in self.revolute])
        # for each link (except the root): which actuated joint drives it, or -1 if fixed
        self._q_of_joint = []
        k = 0
        for j in self.joints:
            self._q_of_joint.append(k if j.type == "revolute" else -1)
            k += j.type == "revolute"
        # link -> index of the last actuated joint upstream of it (-1: none, e.g. base_link)
        self.link_joint = np.full(len(self.links), -1)
        for i in range(1, len(self.links)):
            qi = self._q_of_joint[i - 1]
            self.link_joint[i] = qi if qi >= 0 else self.link_joint[self.parent_index[i]]
        self._home = self.link_frames(np.zeros(self.dof))

    @staticmethod
    def _order(joints: list[Joint], root: str) -> list[Joint]:
        """Topological order from the root; every joint must hang off a known link."""
        by_parent: dict[str, list[Joint]] = {}
        for j in joints:
            if j.type not in ("revolute", "fixed"):
                raise ValueError(f"joint '{j.name}' has type '{j.type}'; only revolute and fixed are supported")
            by_parent.setdefault(j.parent, []).append(j)
        out, stack = [], [root]
        while stack:
            link = stack.pop()
            for j in by_parent.get(link, []):
                out.append(j)
                stack.append(j.child)
        if len(out) != len(joints):
            missing = sorted({j.name for j in joints} - {j.name for j in out})
            raise ValueError(f"joints not connected to root link '{root}': {missing}")
        return out

    @property
    def dof(self) -> int:
        return len(self.revolute)

    # --- kinematics -----------------------------------------------------------------
    def link_frames(self, q) -> np.ndarray:
        """Base-frame transforms of every link: q (B, dof) or (dof,) -> (B, L, 4, 4) or (L, 4, 4)."""
        q = np.asarray(q, dtype=float)
        single = q.ndim == 1
        q = np.atleast_2d(q)
        if q.shape[-1] != self.dof:
            raise ValueError(f"expected {self.dof} joint angles, got shape {q.shape}")
        B = q.shape[0]
        T = np.empty((B, len(self.links), 4, 4))
        T[:, 0] = np.eye(4)
        for i, j in enumerate(self.joints, start=1):
            local = np.broadcast_to(j.origin, (B, 4, 4)).copy()
            qi = self._q_of_joint[i - 1]
            if qi >= 0:
                local[:, :3, :3] = j.origin[:3, :3] @ axis_angle_matrix(j.axis, q[:, qi])
            T[:, i] = T[:, self.parent_index[i]] @ local
        return T[0] if single else T

    def frame(self, q, link: str) -> np.ndarray:
        return self.link_frames(q)[..., self.link_index[link], :, :]

    @property
    def home_frames(self) -> np.ndarray:
        return self._home

    def pose_points(self, q, P_initial: np.ndarray, labels: np.ndarray) -> np.ndarray:
        """Eq. (2): move the home cloud to pose q.

        ``P_initial`` (m, 3) is in the base frame at the home pose, ``labels`` (m,) the
        link index of each point.  Returns ``P_ref`` (B, m, 3) or (m, 3).
        """
        q = np.asarray(q, dtype=float)
        T = self.link_frames(q)
        # T_link(q) @ T_link(0)^-1 maps a home point of that link to its posed position
        rel = T @ np.linalg.inv(self._home)
        rel = rel[..., labels, :, :]  # (..., m, 4, 4)
        return np.einsum("...mij,mj->...mi", rel[..., :3, :3], P_initial) + rel[..., :3, 3]

    # --- the spherical wrist's twin -----------------------------------------------------
    @property
    def has_wrist_flip(self) -> bool:
        """True when the last three joints form a spherical wrist (axes through one point, the middle one
        square to the others), as on the KR 6: then ``wrist_flip`` gives a second pose with the same flange."""
        if getattr(self, "_wrist_flip", None) is None:
            self._wrist_flip = False
            if self.dof >= 3:
                rng = np.random.default_rng(0)
                q = rng.uniform(-2.0, 2.0, size=(4, self.dof))
                a = self.link_frames(q)[:, -1]
                b = self.link_frames(self._flip_mod(q))[:, -1]
                self._wrist_flip = bool(np.abs(a - b).max() < 1e-9)
        return self._wrist_flip

    def _flip_mod(self, q) -> np.ndarray:
        q = np.array(q, dtype=float, copy=True)
        q[..., -3] += np.pi
        q[..., -2] *= -1.0
        q[..., -1] += np.pi
        return q

    def wrist_flip(self, q) -> np.ndarray | None:
        """The spherical wrist's twin of q: (q4 + pi, -q5, q6 + pi), which puts the flange and the tool exactly
        where q does (and moves links 4-5 by a few mm on the KR 6), so a camera cannot tell the two apart.
        The angles are brought into the limits; None when the robot has no such wrist or the twin is more than
        ``TWIN_LIMIT_TOLERANCE`` outside (within it: put on the limit)."""
        if not self.has_wrist_flip:
            return None
        return self._into_limits(self._flip_mod(np.asarray(q, dtype=float).reshape(self.dof)),
                                 (self.dof - 3, self.dof - 1))

    def shoulder_twin(self, q) -> np.ndarray | None:
        """The shoulder's near-twin of q: (q1 + pi, -pi - q2, -q3), the wrist joints unchanged.

        Not an exact twin: on the KR 6 it moves the arm's link origins by 50-133 mm (the shoulder offset, and
        every link shows its other side), but a single image with link 1 hidden and the arm seen side-on is
        read either way (the evaluation's joint-1 half turns are all of this form).  Angles brought into the
        limits (up to ``TWIN_LIMIT_TOLERANCE`` outside: put on the limit); None for an arm without a spherical
        wrist (not this kind of arm) or when the twin is further outside."""
        if not (self.has_wrist_flip and self.dof == 6):
            return None
        f = np.asarray(q, dtype=float).reshape(self.dof).copy()
        f[0] += np.pi
        f[1] = -np.pi - f[1]
        f[2] = -f[2]
        return self._into_limits(f, (0, 1, 2))

    def image_twins(self, q) -> list[np.ndarray]:
        """The poses a single image may be read as instead of q: the wrist twin, the shoulder twin and both
        (those within the limits).  The fault monitor compares an encoder with the one nearest it."""
        return [t for t in self.image_twin_slots(q) if t is not None]

    def image_twin_slots(self, q) -> tuple[np.ndarray | None, np.ndarray | None, np.ndarray | None]:
        """:meth:`image_twins` in fixed places, (wrist, shoulder, both), None for one outside the limits: for
        figures kept per twin."""
        shoulder = self.shoulder_twin(q)
        return self.wrist_flip(q), shoulder, None if shoulder is None else self.wrist_flip(shoulder)

    def _into_limits(self, f: np.ndarray, joints, tolerance: float = TWIN_LIMIT_TOLERANCE) -> np.ndarray | None:
        """The twin's angles brought into the limits by whole turns; one at most ``tolerance`` outside is put
        on the limit (the twin of an estimate near a limit lands outside by the estimate's error); else None."""
        two_pi = 2.0 * np.pi
        for j in joints:
            lo, hi = self.lower[j] - tolerance, self.upper[j] + tolerance
            for k in (0, -1, 1, -2, 2):
                if lo <= f[j] + k * two_pi <= hi:
                    f[j] = np.clip(f[j] + k * two_pi, self.lower[j], self.upper[j])
                    break
            else:
                return None
        return f if self.in_limits(f) else None

    def in_limits(self, q, margin: float = 0.0) -> np.ndarray:
        q = np.asarray(q)
        return np.all((q >= self.lower + margin) & (q <= self.upper - margin), axis=-1)

    def random_poses(self, n: int, rng: np.random.Generator) -> np.ndarray:
        return rng.uniform(self.lower, self.upper, size=(n, self.dof))

    # --- (de)serialization for the model metadata --------------------------------------
    def to_dict(self) -> dict:
        return {"name": self.name, "root": self.root, "joints": [j.to_dict() for j in self.joints]}

    @staticmethod
    def from_dict(d: dict) -> RobotModel:
        return RobotModel(d["name"], [Joint.from_dict(j) for j in d["joints"]], d.get("root", "base_link"))
