"""Robot poses for the synthetic data: random valid poses and smooth joint trajectories.

Validity of a pose ``q`` (radians, the model's actuated joints in order):

- within the joint limits (shrunk by an optional margin, optionally narrowed per joint);
- **no self-collision**: MuJoCo collision (``mj_collision``) of the convex hulls of each
  link's visual meshes plus the tool primitives (exact boxes / cylinders), in a kinematic
  tree built from the same :class:`RobotModel` (hinges on the URDF axes).  Pairs of links
  connected by a joint always touch and are excluded, as is any other pair that already
  touches at the home pose.  Convex hulls over-approximate concave links a little (e.g.
  the forearm fork), so this is conservative: a few valid poses near contact are rejected,
  no colliding one is accepted.
- **no floor penetration**: every link except ``base_link`` stays ``floor_clearance`` above
  z = 0: a MuJoCo plane at that height collides with the same hulls and tool primitives.
  The lowest point of a mesh is a vertex of its hull, so this test is exact.

Both tests run in one ``mj_kinematics`` + ``mj_collision`` call, ~10-20 us per pose.

Rejection sampling draws uniform poses inside the limits and keeps the valid ones.
:func:`smooth_trajectory` joins valid via points with minimum-jerk segments (zero velocity
and acceleration at each via point, like a robot program's point-to-point moves), timed so
that no joint exceeds a fraction of its maximum velocity, every sample checked for validity.
"""
from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from armpose_ros.kinematics import RobotModel


def _quat(R: np.ndarray) -> np.ndarray:
    q = np.empty(4)
    mujoco.mju_mat2Quat(q, np.asarray(R, float).ravel())
    return q


class PoseChecker:
    """Self-collision and floor tests of poses of the KR6 (with its tool)."""

    def __init__(self, tool="gripper", floor_clearance: float = 0.01, self_clearance: float = 0.0,
                 check_self_collision: bool = True, check_floor: bool = True, limit_margin_deg: float = 0.0,
                 ranges_deg=None, description=None):
        from armpose_ros.tool import get_tool
        from offline.sim.robot_mesh import kr6, link_meshes

        desc = description if description is not None else kr6(tool if isinstance(tool, str) else "none")[0]
        self.tool = get_tool(tool)
        self.model: RobotModel = desc.model
        self.floor_clearance, self.self_clearance = float(floor_clearance), float(self_clearance)
        self.check_self, self.check_floor = bool(check_self_collision), bool(check_floor)
        margin = np.radians(limit_margin_deg)
        lo, hi = self.model.lower + margin, self.model.upper - margin
        if ranges_deg is not None:
            if len(ranges_deg) != self.model.dof:
                raise ValueError(f"poses.ranges_deg needs {self.model.dof} entries (null for the limits), "
                                 f"got {len(ranges_deg)}")
            for i, rg in enumerate(ranges_deg):
                if rg is not None:
                    lo[i], hi[i] = max(lo[i], np.radians(rg[0])), min(hi[i], np.radians(rg[1]))
        if np.any(lo >= hi):
            bad = [self.model.joint_names[i] for i in np.nonzero(lo >= hi)[0]]
            raise ValueError(f"empty joint range for {bad} after margins / ranges_deg")
        self.lower, self.upper = lo, hi

        # convex hull of each visual mesh (link frame); tool primitives are added as exact geoms
        hulls: dict[str, list] = {}
        for lm in link_meshes(desc, self.tool):
            if lm.part == "tool":
                continue
            hulls.setdefault(lm.link, []).append(lm.mesh.convex_hull)
        root = self.model.root

        # MuJoCo kinematic tree with hull geoms
        spec = mujoco.MjSpec()
        spec.modelname = "armpose_collision"
        bodies = {root: spec.worldbody.add_body(name=root)}
        for j in self.model.joints:
            b = bodies[j.parent].add_body(name=j.child, pos=j.origin[:3, 3], quat=_quat(j.origin[:3, :3]))
            if j.type == "revolute":
                b.add_joint(name=j.name, type=mujoco.mjtJoint.mjJNT_HINGE, axis=j.axis)
            bodies[j.child] = b
        k = 0
        for ln, hs in hulls.items():
            for h in hs:
                name = f"hull_{k}"
                mesh = spec.add_mesh(name=name, uservert=np.asarray(h.vertices, np.float32).ravel().tolist(),
                                     userface=np.asarray(h.faces, np.int32).ravel().tolist())
                mesh.inertia = mujoco.mjtMeshInertia.mjMESH_INERTIA_SHELL
                bodies[ln].add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_MESH, meshname=name,
                                    margin=self.self_clearance, contype=3, conaffinity=3, mass=1.0)
                k += 1
        for i, p in enumerate(self.tool.primitives):
            kw = dict(name=f"tool_{i}", pos=p.xyz, margin=self.self_clearance, contype=3, conaffinity=3, mass=0.1)
            if p.kind == "box":
                bodies[self.tool.link].add_geom(type=mujoco.mjtGeom.mjGEOM_BOX, size=np.asarray(p.size) / 2, **kw)
            else:
                bodies[self.tool.link].add_geom(type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[p.size[0], p.size[1] / 2, 0],
                                                quat=[np.sqrt(0.5), 0, np.sqrt(0.5), 0], **kw)
        # the floor: a plane at z = floor_clearance; base_link is static like the world, so MuJoCo
        # never tests it against the floor.  A contact with the plane means some hull vertex is below it.
        spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 1],
                                pos=[0, 0, self.floor_clearance], contype=2 if self.check_floor else 0,
                                conaffinity=2 if self.check_floor else 0)
        geom_links = [ln for ln in hulls] + ([self.tool.link] if self.tool.primitives else [])
        geom_links = list(dict.fromkeys(geom_links))
        # exclude pairs of links joined by a joint (walking up through links without geometry)
        self.excluded: list[tuple[str, str]] = []
        for ln in geom_links:
            i = self.model.link_index[ln]
            p = self.model.parent_index[i]
            while p >= 0 and self.model.links[p] not in geom_links:
                p = self.model.parent_index[p]
            if p >= 0:
                spec.add_exclude(bodyname1=self.model.links[p], bodyname2=ln)
                self.excluded.append((self.model.links[p], ln))
        self._spec = spec
        self._compile()
        # anything else touching at home is by construction (e.g. hull overlap near a joint)
        touching = self._contact_pairs(np.zeros(self.model.dof))
        if touching:
            for a, b in touching:
                spec.add_exclude(bodyname1=a, bodyname2=b)
                self.excluded.append((a, b))
            self._compile()

    def _compile(self):
        self.mj = self._spec.compile()
        self.data = mujoco.MjData(self.mj)
        self._floor_geom = mujoco.mj_name2id(self.mj, mujoco.mjtObj.mjOBJ_GEOM, "floor")
        self._body_of_link = np.array([mujoco.mj_name2id(self.mj, mujoco.mjtObj.mjOBJ_BODY, ln)
                                       for ln in self.model.links])
        self._qadr = np.array([self.mj.jnt_qposadr[mujoco.mj_name2id(self.mj, mujoco.mjtObj.mjOBJ_JOINT, n)]
                               for n in self.model.joint_names])

    def _contact_pairs(self, q) -> list[tuple[str, str]]:
        self._collide(q)
        d, m = self.data, self.mj
        pairs = set()
        for c in d.contact[:d.ncon]:
            if self._floor_geom in (c.geom1, c.geom2):
                continue
            a, b = m.body(m.geom_bodyid[c.geom1]).name, m.body(m.geom_bodyid[c.geom2]).name
            pairs.add(tuple(sorted((a, b))))
        return sorted(pairs)

    def _collide(self, q) -> int:
        d = self.data
        d.qpos[self._qadr] = q
        mujoco.mj_kinematics(self.mj, d)
        mujoco.mj_collision(self.mj, d)
        return d.ncon

    def _check(self, q) -> tuple[bool, bool]:
        """(self collision, floor penetration) of one pose."""
        if self._collide(q) == 0:
            return False, False
        selfc = floor = False
        for c in self.data.contact[:self.data.ncon]:
            if self._floor_geom in (c.geom1, c.geom2):
                floor |= c.dist < 0  # robot geoms carry the self_clearance margin; the floor has its own
            else:
                selfc = True
        return selfc, floor

    def link_frames(self, q) -> np.ndarray:
        """``RobotModel.link_frames(q)`` for one pose (L, 4, 4), from MuJoCo's forward kinematics
        of the same chain (~10x faster than the numpy version for a single pose)."""
        d = self.data
        d.qpos[self._qadr] = q
        mujoco.mj_kinematics(self.mj, d)
        T = np.zeros((len(self._body_of_link), 4, 4))
        T[:, :3, :3] = d.xmat[self._body_of_link].reshape(-1, 3, 3)
        T[:, :3, 3] = d.xpos[self._body_of_link]
        T[:, 3, 3] = 1.0
        return T

    # --- tests -------------------------------------------------------------------------
    def in_range(self, q) -> np.ndarray:
        q = np.atleast_2d(q)
        return np.all((q >= self.lower - 1e-12) & (q <= self.upper + 1e-12), axis=-1)

    def self_collision(self, q) -> np.ndarray:
        """(B,) True where non-adjacent links (convex hulls, tool primitives) collide."""
        q = np.atleast_2d(np.asarray(q, float))
        return np.array([self._check(qi)[0] for qi in q], dtype=bool) if self.check_self else np.zeros(len(q), bool)

    def floor_penetration(self, q) -> np.ndarray:
        """(B,) True where some link other than the base dips below ``floor_clearance``."""
        q = np.atleast_2d(np.asarray(q, float))
        return np.array([self._check(qi)[1] for qi in q], dtype=bool) if self.check_floor else np.zeros(len(q), bool)

    def valid(self, q) -> np.ndarray:
        """(B,) within the ranges, no self-collision (if checked), no floor penetration (if checked)."""
        q = np.atleast_2d(np.asarray(q, float))
        ok = self.in_range(q)
        for i in np.nonzero(ok)[0]:
            selfc, floor = self._check(q[i])
            ok[i] = not ((selfc and self.check_self) or (floor and self.check_floor))
        return ok

    # --- sampling ----------------------------------------------------------------------
    def sample(self, n: int, rng: np.random.Generator, max_tries: int = 10000) -> np.ndarray:
        """``n`` valid poses, uniform inside the (narrowed) limits, by rejection."""
        out, tries = [], 0
        while len(out) < n:
            k = max(8, 2 * (n - len(out)))
            q = rng.uniform(self.lower, self.upper, size=(k, self.model.dof))
            tries += k
            out.extend(q[self.valid(q)])
            if tries > max_tries * max(n, 1) and len(out) < n:
                raise RuntimeError(f"found only {len(out)} valid poses in {tries} tries: the pose constraints "
                                   "(limits, ranges_deg, floor_clearance, self_clearance) leave almost nothing")
        return np.asarray(out[:n])

    def sample_one(self, rng: np.random.Generator) -> np.ndarray:
        """One valid pose; draws poses one at a time so the RNG use depends only on the outcome."""
        for _ in range(100000):
            q = rng.uniform(self.lower, self.upper)
            if self.valid(q)[0]:
                return q
        raise RuntimeError("no valid pose found in 100000 tries; check the pose constraints")


# --------------------------------------------------------------------------------------
# smooth trajectories
# --------------------------------------------------------------------------------------
@dataclass
class Trajectory:
    t: np.ndarray  # (T,) seconds
    q: np.ndarray  # (T, dof) rad
    qd: np.ndarray  # (T, dof) rad/s
    via: np.ndarray  # (K, dof) the via points (rest poses)


def _min_jerk(s):
    return s ** 3 * (10 - 15 * s + 6 * s * s), s ** 2 * (30 - 60 * s + 30 * s * s)


def smooth_trajectory(checker: PoseChecker, rng: np.random.Generator, duration: float, rate: float = 30.0,
                      start=None, speed_fraction: float = 0.25, max_step_deg: float = 90.0,
                      dwell: tuple[float, float] = (0.0, 0.6), min_segment: float = 0.6,
                      max_tries: int = 200) -> Trajectory:
    """A valid joint trajectory sampled at ``rate`` Hz for ``duration`` seconds.

    Via points are valid poses at most ``max_step_deg`` per joint from the previous one; each
    segment is a minimum-jerk move whose duration keeps every joint below ``speed_fraction``
    of its URDF velocity limit (peak min-jerk speed is 1.875 x mean); a random ``dwell``
    (seconds) follows each via point.  Every sample is checked with ``checker.valid``;
    a segment that fails is redrawn.
    """
    if duration <= 0 or rate <= 0:
        raise ValueError("duration and rate must be positive")
    model = checker.model
    vmax = np.array([j.velocity for j in model.revolute], float)
    vmax = np.where(vmax > 0, vmax, np.radians(180.0)) * speed_fraction
    dt = 1.0 / rate
    q0 = checker.sample_one(rng) if start is None else np.asarray(start, float)
    if not checker.valid(q0)[0]:
        raise ValueError("the start pose of the trajectory is not valid")
    step = np.radians(max_step_deg)
    ts, qs, qds, via = [0.0], [q0], [np.zeros_like(q0)], [q0]
    t = 0.0
    while t < duration:
        for _ in range(max_tries):
            q1 = np.clip(q0 + rng.uniform(-step, step, q0.shape), checker.lower, checker.upper)
            T = max(min_segment, float(np.max(1.875 * np.abs(q1 - q0) / vmax)))
            n = max(1, int(np.ceil(T / dt)))
            s = np.arange(1, n + 1) / n
            pos, vel = _min_jerk(s)
            seg = q0 + pos[:, None] * (q1 - q0)
            if checker.valid(seg).all():
                break
        else:
            raise RuntimeError(f"no valid trajectory segment from {np.round(q0, 3).tolist()} in {max_tries} tries")
        segd = vel[:, None] * (q1 - q0) / (n * dt)
        ts.extend(t + np.arange(1, n + 1) * dt)
        qs.extend(seg)
        qds.extend(segd)
        t += n * dt
        hold = int(round(rng.uniform(*dwell) / dt))
        ts.extend(t + np.arange(1, hold + 1) * dt)
        qs.extend([q1] * hold)
        qds.extend([np.zeros_like(q1)] * hold)
        t += hold * dt
        via.append(q1)
        q0 = q1
    ts, qs, qds = np.asarray(ts), np.asarray(qs), np.asarray(qds)
    keep = ts <= duration + 1e-9
    return Trajectory(ts[keep], qs[keep], qds[keep], np.asarray(via))
