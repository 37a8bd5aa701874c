"""From a predicted point cloud to joint angles: pose estimator, optimizer, refinement, confidence.

Paper sections III.B (pose estimator) and III.C (optimizer), for any serial arm of revolute joints
described by a :class:`RobotModel` (the KR 6 R900 sixx here).  The loops run as compiled kernels
(:mod:`armpose_ros.fit_kernels`, numba): 0.5 ms a fit where numpy's per-call overhead made it 5.4 ms.

Pipeline of :meth:`PoseFitter.fit` for one camera frame:

1. **Averaging** (III.B): the n predicted clouds, one per viewpoint, are brought back to the
   base frame with ``T_V^-1`` and averaged point by point into ``P_predict`` (m, 3).
2. **Estimator** (eq. 4, :meth:`PoseFitter.estimate`): joint by joint from the base.  For joint
   j the predicted points are expressed in the frame of joint j *before* its rotation (built
   from the angles just found for joints < j: the earlier joints' effect undone), the model
   points in the frame *after* it; the rotation about the known axis u that maps one onto the
   other is solved in closed form, weighted least squares: with M = sum_i w_i a_i b_i^T,
   ``theta = atan2(S, C)``, C = tr M - u^T M u, S = sum_i w_i b_i . (u x a_i); exact for
   noise-free points, whatever the weights.

   * Pass 0 is the paper's: joint j from the points of its own link (the links joint j drives
     directly; the tool is part of link_6).  Before any point has been judged, each point's
     weight is made robust with what a rotation about u cannot change, its distance to the
     axis and its height along it: a point whose radius or height differs from the model's by
     e weighs (r_model / r_pred) / (1 + e^2 / max_error^2), which bounds the pull of gross
     outliers far from the axis.
   * Own-link points alone are badly conditioned for several joints: the link_1 turret is
     nearly a cylinder about axis 1 with a ~0.1 m lever arm, link_3 is small, and joints 4-6
     then see only their own small links (compare ``downstream=False`` in the benchmark).  So
     ``sweeps`` more passes follow in which joint j uses the points of *all* links downstream
     of it, with the later joints' effect removed by their current estimate (the model points
     are posed with it, then expressed in joint j's frame after its rotation).  This is block
     coordinate descent on the least-squares objective, each step the exact 1-D optimum, and
     noise-free data stays exact.  The weights are re-computed before each sweep from the
     residuals, w = 1 / (1 + (r / max_error)^2) (IRLS for a Cauchy loss), so the outliers
     that the first pass could not see do not drag the sweeps.  A sweep needs only per-link
     weighted moments of the points (posed with the current frames by 3x3 algebra), so its
     cost does not grow with the number of points.
   * Angles are resolved at every step: the closed form gives an angle mod 2 pi; of the
     representatives ``theta + 2 pi k`` inside the joint limits the one closest to ``q_ref``
     (default 0) is taken, and when none is inside, the limit closest in angular distance.
     This is the exact constrained 1-D optimum, because the one-axis cost is
     ``const - A cos(theta - theta*)``.  For joint 6 (+-350 deg) and joint 4 (+-185 deg) an
     angle and the same angle +-360 deg look identical, so no camera can tell them apart:
     the representative nearest ``q_ref`` is returned (pass the encoder reading or the
     previous output as ``q_ref`` to follow a joint beyond +-180 deg).
3. **Optimizer** (III.C): pose the home cloud with the estimate, compute each point's
   distance to ``P_predict``, drop the worst and re-estimate, until the largest error of the
   kept points is below ``max_error``.  One point per re-estimate is too slow for the 3 ms
   budget, so each iteration drops *every* kept point whose error is at least ``drop_ratio``
   times the worst one (and above ``max_error``), then re-estimates with
   ``reestimate_sweeps`` warm-started sweeps on the kept points.  ``drop_ratio=1`` is the
   paper's one-at-a-time rule; the default 0.3 drops the worst and all nearly as bad, so gross
   outliers go in a few iterations while points near the threshold still go a few at a time,
   and the loop ends, as in the paper, when the worst kept error is below the threshold.  A
   link never loses its last ``min_keep`` points (every joint stays solvable); such protected
   points that are still above the threshold take part in their own joint's fit only, so they
   cannot pull the earlier joints, they do not count as "the worst" (the loop goes on with the
   droppable points), and they show in the confidence.  In ``paper`` mode
   ``final_sweeps`` more sweeps on the kept points finish the coordinate descent.
   ``downstream=False`` gives the paper's estimator literally (own-link pass only, also as
   the re-estimate of the optimizer), for comparison.
4. **Refinement** (``mode="refine"``, the default, beyond the paper): all six angles at once by
   robust nonlinear least squares (Cauchy loss of scale ``refine_scale`` per coordinate, within
   the joint limits, analytic Jacobian ``d p_i / d q_j = w_j x (p_i - o_j)`` from the
   kinematics) over the kept points, started from the optimizer's result.  A hand-written
   Levenberg-Marquardt solves it (``refine_solver="lm"``); ``scipy.optimize.least_squares``
   (trust-region reflective, ``"scipy"``) is kept as its reference: the same cost, about 2 ms
   less a fit (on the evaluation's 6000 images the two give the same RMSE).
   **Wrist search** (``wrist_search`` > 0, the default, beyond the paper): the drop loop and the
   refinement descend into the basin of their start, and for the wrist that start (the estimator's
   sweeps from 0) is often the wrong basin: the network's cloud holds the wrist, the fit loses it.  So
   the refinement's robust cost over every usable point is evaluated on a grid of joints 4-6 (8 x 6 x 6
   angles, joints 1-3 as fitted), the refinement runs from the ``wrist_search`` best cells, and when
   the best of those beats the fit, the drop loop and refinement finish from it (kept only if its cost
   is no higher).  On 150 fresh random renders with the shipped model: the wrist's twin-resolved
   median error 16.4 / 10.6 / 25.6 -> 8.2 / 7.2 / 14.5 deg, joints 1-3 unchanged.
   **Seeded fit** (``q_init``): the same drop loop and refinement started from a given pose (the
   encoder's, for the fault monitor) instead of the estimator's; with ``kept`` given too, the
   refinement alone on those points.  It descends from the encoder's pose into the basin the image
   supports, so its distance to the encoder is the camera's verdict on that encoder, not an echo of it.
5. **Confidence** per joint, in [0, 1]: from the kept points and their robust weights
   (Cauchy weights of their residuals), the residual scale and the conditioning of the fit:
   the Gauss-Newton covariance ``sigma^2 (J^T W J)^-1`` gives a standard deviation
   ``sigma_q`` per joint, which accounts for the lever arms (spread of the points
   perpendicular to the axis) and the coupling between joints; the confidence is
   ``erf(angle_tolerance / (sqrt(2) sigma_q))`` (the probability, under that Gaussian, that
   the error is below the tolerance) times ``min(1, n_eff / min_support)`` where ``n_eff``
   is the robust weight of the points on the links the joint moves.  That covariance assumes
   independent point errors; a network's errors are correlated within an image, so its
   ``sigma_q`` comes out several times too small.  ``sigma_scale`` (per joint, measured on
   fresh images by ``offline.evaluation.calibrate`` and shipped in the model metadata) corrects it, so
   that the confidence is a probability that holds on the model's own errors.  Missing points give no
   information, corrupted ones get tiny weights, so either way the confidence of the joints
   they decide falls towards 0 while the other joints keep theirs: the fault monitor can
   tell "the encoder is wrong" (a confident angle far from the encoder) from "I cannot see
   this joint now" (low confidence).

Inputs are validated: wrong shapes, NaN/inf in points that are not masked out, or fewer than
``min_points`` usable points on the links a joint moves raise ``ValueError``; with
``allow_unobserved=True`` such joints are returned at ``q_ref`` with confidence 0 and
``observed=False`` instead (what a monitor wants when the wrist is out of view).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from . import fit_kernels as _k
from .kinematics import RobotModel
from .viewpoints import from_viewpoints

_CURV_FLOOR = 0.3  # the LM refinement's curvature floor, a fraction of the Cauchy weight (PoseFitter._refine_lm)
SEARCH_NFEV = 8  # the wrist search's refinements find the basin; the fit's own refinement converges in it

MODES = ("paper", "refine")
DEFAULT_ANGLE_TOLERANCE = math.radians(2.0)


@dataclass(frozen=True)
class FitResult:
    """Joint angles from one predicted cloud.

    ``q`` (dof,) rad within the limits; ``confidence`` (dof,) in [0, 1]; ``sigma_q`` (dof,) rad,
    the estimated standard deviation of each angle; ``kept`` (m,) the points the optimizer kept;
    ``residual`` (m,) m, distance of each point to the posed model at ``q`` (NaN where the input
    was masked out); ``observed`` (dof,) False for a joint that had too few points (only with
    ``allow_unobserved``); ``iterations`` of the optimizer's drop loop; ``nfev`` evaluations of
    the refinement (0 in paper mode); ``mode`` 'paper' or 'refine'; ``cost`` the refinement's robust
    cost at ``q`` over every usable point (not only the kept ones), so that fits of the same cloud from
    different starts (blind, seeded at the encoder) can be compared: how well each explains the image.
    """

    q: np.ndarray
    confidence: np.ndarray
    sigma_q: np.ndarray
    kept: np.ndarray
    residual: np.ndarray
    observed: np.ndarray
    iterations: int
    nfev: int
    mode: str
    cost: float = float("nan")


class PoseFitter:
    """Joint angles of a serial arm from a predicted keypoint cloud (paper III.B-C, plus refinement).

    ``P_initial`` (m, 3) is the keypoint cloud at the home pose in the base frame, ``labels``
    (m,) the link index (into ``model.links``) of each point.  ``T_V`` (n, 4, 4), if given,
    lets :meth:`fit` take the n per-viewpoint clouds directly.

    Parameters (lengths in m, angles in rad):
      mode: 'paper' (estimator + drop-the-worst optimizer) or 'refine' (then robust joint LSQ).
      max_error: the optimizer stops when every kept point is closer than this to the model.
      drop_ratio: per iteration, drop kept points with error >= drop_ratio * worst (1 = paper).
      sweeps: downstream passes of the estimator after the paper's own-link pass.
      reestimate_sweeps: warm-started passes after each drop.
      final_sweeps: passes after the drop loop in paper mode (refine mode solves jointly instead).
      downstream: False = the paper's estimator literally (each joint from its own link only).
      max_iterations: cap on the drop loop's iterations.
      min_keep: points per link that the optimizer never drops.
      min_points: fewest usable points on the links a joint moves (else ValueError).
      refine_scale: Cauchy loss scale (m) of the refinement and of the confidence weights.
      refine_max_nfev, refine_tol: cap on the refinement's evaluations, its x/f/g tolerances.
      refine_solver: 'lm' (hand-written Levenberg-Marquardt, default) or 'scipy' (least_squares, the
        reference); the same cost, see :meth:`_refine`.
      sigma_floor: lower bound (m) of the residual scale used for the confidence.
      angle_tolerance: the confidence is P(|error| < angle_tolerance); a scalar or (dof,).
      sigma_scale: factor on ``sigma_q`` (scalar or (dof,), > 0): the calibration of the model that
        predicts the clouds (1: independent point errors, as the covariance assumes).
      min_support: robust point count below which the confidence is scaled down.
      wrist_search: grid cells of joints 4-6 tried as further starts of the drop loop and refinement
        (0: the estimator's start only); see the module doc.
      allow_unobserved: return joints with too few points at q_ref with confidence 0, not raise.
      residual_metric: (3, 3) matrix A; the refinement minimizes |A (posed - predicted)| instead of the
        Euclidean distance.  :func:`camera_depth_metric` down-weights the camera's depth axis, along
        which a monocular prediction errs most.

    Internally the points are sorted by the joint that carries them, so every per-link
    operation works on contiguous slices; inputs and outputs keep the caller's order.
    """

    def __init__(self, model: RobotModel, P_initial, labels, T_V=None, mode: str = "refine",
                 max_error: float = 0.025, drop_ratio: float = 0.3, sweeps: int = 2,
                 reestimate_sweeps: int = 1, final_sweeps: int = 6, max_iterations: int = 50, min_keep: int = 3,
                 min_points: int = 3, refine_scale: float = 0.02, refine_max_nfev: int = 20, refine_tol: float = 1e-6,
                 sigma_floor: float = 0.001, angle_tolerance: float = DEFAULT_ANGLE_TOLERANCE, min_support: float = 5.0,
                 allow_unobserved: bool = False, downstream: bool = True, residual_metric=None, sigma_scale=1.0,
                 refine_solver: str = "lm", wrist_search: int = 4):
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        if not 0.0 < drop_ratio <= 1.0:
            raise ValueError(f"drop_ratio must be in (0, 1], got {drop_ratio}")
        if max_error <= 0 or refine_scale <= 0 or sigma_floor <= 0:
            raise ValueError("max_error, refine_scale and sigma_floor must be positive")
        if min(sweeps, reestimate_sweeps, final_sweeps, max_iterations) < 0 or min_keep < 1 or min_points < 1:
            raise ValueError("sweeps, reestimate_sweeps, final_sweeps, max_iterations must be >= 0, "
                             "min_keep and min_points >= 1")
        self.model = model
        self.mode = mode
        self.metric = None if residual_metric is None else np.asarray(residual_metric, dtype=float).reshape(3, 3)
        self.max_error = float(max_error)
        self.drop_ratio = float(drop_ratio)
        self.sweeps = int(sweeps)
        self.reestimate_sweeps = int(reestimate_sweeps)
        self.final_sweeps = int(final_sweeps)
        self.max_iterations = int(max_iterations)
        self.min_keep = int(min_keep)
        self.min_points = int(min_points)
        self.refine_scale = float(refine_scale)
        self.refine_max_nfev = int(refine_max_nfev)
        self.refine_tol = float(refine_tol)
        if refine_solver not in ("lm", "scipy"):
            raise ValueError(f"refine_solver must be 'lm' or 'scipy', got {refine_solver!r}")
        self.refine_solver = refine_solver
        self.sigma_floor = float(sigma_floor)
        self.angle_tolerance = np.broadcast_to(np.asarray(angle_tolerance, dtype=float), (model.dof,)).copy()
        try:
            self.sigma_scale = np.broadcast_to(np.asarray(sigma_scale, dtype=float), (model.dof,)).copy()
        except ValueError:
            raise ValueError(f"sigma_scale must be a scalar or {model.dof} values, got {sigma_scale!r}") from None
        if not (np.all(np.isfinite(self.sigma_scale)) and np.all(self.sigma_scale > 0)):
            raise ValueError(f"sigma_scale must be positive and finite, got {sigma_scale!r}")
        self.min_support = float(min_support)
        self.allow_unobserved = bool(allow_unobserved)
        self.downstream = bool(downstream)
        if int(wrist_search) < 0:
            raise ValueError(f"wrist_search must be >= 0, got {wrist_search}")
        self.wrist_search = int(wrist_search) if model.dof == 6 else 0  # a spherical wrist: the last three joints

        P0 = np.asarray(P_initial, dtype=float)
        lab = np.asarray(labels)
        if P0.ndim != 2 or P0.shape[1] != 3:
            raise ValueError(f"P_initial must be (m, 3), got shape {P0.shape}")
        if lab.shape != (len(P0),) or not np.issubdtype(lab.dtype, np.integer):
            raise ValueError(f"labels must be {len(P0)} integer link indices, got shape {lab.shape} {lab.dtype}")
        if not np.all(np.isfinite(P0)):
            raise ValueError("P_initial contains NaN or inf")
        if len(lab) and (lab.min() < 0 or lab.max() >= len(model.links)):
            raise ValueError(f"labels must index the model's {len(model.links)} links")
        self.P_initial = P0
        self.labels = lab.astype(int)
        self.m = len(P0)
        self.dof = model.dof
        self._build_chain()

        k = model.link_joint[self.labels]  # joint carrying each point (-1: base)
        self.joint_of_point = k
        self._perm = np.argsort(k, kind="stable")
        self._inv = np.empty_like(self._perm)
        self._inv[self._perm] = np.arange(self.m)
        ks = k[self._perm]
        # sorted order: points of joint j (own link) are [start[j], start[j+1]); downstream [start[j], m)
        self._start = np.searchsorted(ks, np.arange(self.dof + 1), side="left")
        self._start[self.dof] = self.m
        self._ks = ks
        self._down_s = ks[:, None] >= np.arange(self.dof)[None, :]  # (m, dof)
        Ps = P0[self._perm]
        a = Ps.copy()
        for j in range(self.dof):
            s = slice(self._start[j], self._start[j + 1])
            a[s] = (Ps[s] - self._C0[j][:3, 3]) @ self._C0[j][:3, :3]
        self._a = a  # sorted points in the frame of the joint that carries them
        # own-link points about their joint's axis: height, perpendicular part, radius (for eq. 4), sorted order
        ua = np.zeros(self.m)
        ap = np.zeros((self.m, 3))
        for j in range(self.dof):
            s = slice(self._start[j], self._start[j + 1])
            ua[s] = a[s] @ self.axes[j]
            ap[s] = a[s] - ua[s, None] * self.axes[j]
        self._own = (ua, ap, np.linalg.norm(ap, axis=1))
        self._g = (ks + 1).astype(np.int64)  # the frame carrying each sorted point: 0 base, j + 1 joint j's child
        self._st = self._start.astype(np.int64)
        counts = self.m - self._start[:self.dof]
        short = [model.joint_names[j] for j in range(self.dof) if counts[j] < self.min_points]
        if short:
            raise ValueError(f"the keypoints leave joint(s) {short} with fewer than {self.min_points} points "
                             f"on the links they move")
        self.T_V = None if T_V is None else self._check_T_V(T_V)
        self._wrist_grid = self._make_wrist_grid() if self.wrist_search else np.zeros((0, 3))

    # --- chain ------------------------------------------------------------------------
    def _build_chain(self):
        """Serial chain of the actuated joints: C_j(q) = C_{j-1}(q) G_j Rot(u_j, q_j)."""
        m = self.model
        H = m.home_frames
        child = [m.link_index[j.child] for j in m.revolute]
        parent = [m.link_index[j.parent] for j in m.revolute]
        G = []
        for j, jt in enumerate(m.revolute):
            if m.link_joint[parent[j]] != j - 1:
                raise ValueError(f"joint '{jt.name}' does not follow joint {j - 1} in a serial chain; "
                                 "the fitter supports serial arms only")
            Cprev = np.eye(4) if j == 0 else H[child[j - 1]]
            G.append(np.linalg.inv(Cprev) @ H[parent[j]] @ jt.origin)
        G = np.stack(G)
        self._GR = G[:, :3, :3].copy()
        self._GR_eye = [bool(np.abs(g - np.eye(3)).max() < 1e-14) for g in self._GR]
        self._GR[self._GR_eye] = np.eye(3)  # exact, so that skipping the product changes nothing
        self._Gt = G[:, :3, 3].copy()
        self.axes = np.stack([jt.axis / np.linalg.norm(jt.axis) for jt in m.revolute])
        self._C0 = np.stack([H[c] for c in child])
        self._lower = m.lower.astype(float)
        self._upper = m.upper.astype(float)
        self._chain = _k.Chain(self._GR, np.array(self._GR_eye), self._Gt, self.axes, self._lower, self._upper)

    def fk(self, q) -> tuple[np.ndarray, np.ndarray]:
        """Frames of the actuated joints' child links at q: R (dof, 3, 3), t (dof, 3) in the base frame."""
        return _k.fk(self._chain, np.ascontiguousarray(q, dtype=float))

    def _pose_s(self, frames, idx=None) -> np.ndarray:
        """Posed keypoints in the internal (sorted) order; only those at ``idx`` if given."""
        g, a = (self._g, self._a) if idx is None else (self._g[idx], self._a[idx])
        return _k.pose(frames[0], frames[1], g, a)

    def _jac_s(self, frames, Pm, idx=None) -> np.ndarray:
        """d P_i / d q_j = w_j x (P_i - o_j) for points downstream of joint j: (m, 3, dof), sorted order.

        With ``idx``, ``Pm`` holds only those points and the rows are theirs."""
        return _k.jac(self._chain, frames[0], frames[1], Pm, self._down_s if idx is None else self._down_s[idx])

    def pose_points(self, q) -> np.ndarray:
        """The keypoints posed at q (m, 3), in the caller's order; equals ``model.pose_points`` (eq. 2)."""
        return self._pose_s(self.fk(q))[self._inv]

    def jacobian(self, q) -> np.ndarray:
        """Analytic Jacobian of the posed keypoints (m, 3, dof), in the caller's order."""
        F = self.fk(q)
        return self._jac_s(F, self._pose_s(F))[self._inv]

    # --- the wrist's basins --------------------------------------------------------------
    def _make_wrist_grid(self) -> np.ndarray:
        """(288, 3) starts of joints 4-6: 8 x 6 x 6 angles spread over their ranges (within the limits)."""
        lo, hi = self._lower[3:], self._upper[3:]
        axes = []
        for n, a, b in zip((8, 6, 6), lo, hi, strict=True):
            a, b = max(a, -np.pi), min(b, np.pi)
            axes.append(a + (b - a) * (np.arange(n) + 0.5) / n)
        return np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)

    def _robust_costs(self, Q, Ps, ms, first: int = 0, cheap: bool = False) -> np.ndarray:
        """The refinement's robust cost (Cauchy, per coordinate, through the metric) over the usable points carried by
        frame ``first`` or later, at each pose of Q (n, dof); ``cheap``: a Geman-McClure screen instead."""
        A = np.eye(3) if self.metric is None else self.metric
        return _k.robust_costs(self._chain, np.ascontiguousarray(np.atleast_2d(Q), dtype=float), Ps, ms, self._g,
                               self._a, A, self.refine_scale, first, cheap)

    def _search_wrist(self, q, Ps, ms, obs):
        """The wrist's basin of lowest robust cost: the refinement (``SEARCH_NFEV`` evaluations) run on every usable
        point from the ``wrist_search`` grid cells of joints 4-6 (joints 1-3 at q) that screen best on the wrist's
        points; the winner, when it beats q, returned for the drop loop and refinement to finish; None when q's basin
        stays."""
        if not (self.wrist_search and obs[3:].all()):
            return None
        Q = np.repeat(np.asarray(q, dtype=float)[None], len(self._wrist_grid), axis=0)
        Q[:, 3:] = self._wrist_grid
        screen = self._robust_costs(Q, Ps, ms, first=4, cheap=True)  # frames 4-6: the links of joints 4-6
        starts = Q[np.argsort(screen, kind="stable")[:self.wrist_search]]
        best, best_cost = None, float(self._robust_costs(q, Ps, ms)[0])
        for s in starts:
            x, _ = self._refine(s, Ps, ms, obs, max_nfev=SEARCH_NFEV)
            c = float(self._robust_costs(x, Ps, ms)[0])
            if c < best_cost:
                best, best_cost = x, c
        return best

    # --- angles -----------------------------------------------------------------------
    def resolve(self, theta: float, j: int, ref: float = 0.0) -> float:
        """theta (mod 2 pi) -> the representative within joint j's limits closest to ref, else the
        limit closest in angular distance (the exact constrained optimum of the one-axis fit)."""
        return float(_k.resolve(float(theta), self._lower[j], self._upper[j], float(ref)))

    def _resolve_all(self, q, q_ref):
        return np.array([self.resolve(q[j], j, q_ref[j]) for j in range(self.dof)])

    # --- input checks -----------------------------------------------------------------
    def _check_T_V(self, T_V) -> np.ndarray:
        T_V = np.asarray(T_V, dtype=float)
        if T_V.ndim != 3 or T_V.shape[1:] != (4, 4) or len(T_V) < 1:
            raise ValueError(f"T_V must be (n, 4, 4), got shape {T_V.shape}")
        if not np.all(np.isfinite(T_V)):
            raise ValueError("T_V contains NaN or inf")
        R = T_V[:, :3, :3]
        if np.abs(R @ R.transpose(0, 2, 1) - np.eye(3)).max() > 1e-6:
            raise ValueError("T_V rotations are not orthonormal")
        return T_V

    def _check_mask(self, mask) -> np.ndarray:
        if mask is None:
            return np.ones(self.m, dtype=bool)
        mask = np.asarray(mask)
        if mask.shape != (self.m,) or mask.dtype != bool:
            raise ValueError(f"mask must be a boolean array of shape ({self.m},), got {mask.shape} {mask.dtype}")
        return mask

    def _check_predict(self, P, mask) -> np.ndarray:
        P = np.asarray(P, dtype=float)
        if P.shape != (self.m, 3):
            raise ValueError(f"P_predict must be ({self.m}, 3), got shape {P.shape}")
        bad = ~np.all(np.isfinite(P), axis=1) & mask
        if bad.any():
            raise ValueError(f"P_predict has NaN or inf at {int(bad.sum())} point(s) (first index "
                             f"{int(np.flatnonzero(bad)[0])}); mask them out explicitly if they are not visible")
        return P

    def _check_ref(self, q_ref) -> np.ndarray:
        if q_ref is None:
            return np.zeros(self.dof)
        q_ref = np.asarray(q_ref, dtype=float)
        if q_ref.shape != (self.dof,) or not np.all(np.isfinite(q_ref)):
            raise ValueError(f"q_ref must be {self.dof} finite angles, got {q_ref}")
        return q_ref

    def _counts(self, valid_s) -> np.ndarray:
        """Usable points on the links each joint moves (sorted-order mask)."""
        c = np.concatenate([np.cumsum(valid_s[::-1])[::-1], [0]])
        return c[self._start[:self.dof]]

    def observed(self, mask=None) -> np.ndarray:
        """Joints with at least ``min_points`` usable points on the links they move."""
        return self._counts(self._check_mask(mask)[self._perm]) >= self.min_points

    def _require(self, valid_s) -> np.ndarray:
        counts = self._counts(valid_s)
        obs = counts >= self.min_points
        if not obs.all() and not self.allow_unobserved:
            names = [self.model.joint_names[j] for j in np.flatnonzero(~obs)]
            raise ValueError(f"too few usable points for joint(s) {names} ({counts[~obs].tolist()} < "
                             f"{self.min_points} on the links they move); cannot estimate them")
        return obs

    # --- pose estimator (III.B) -------------------------------------------------------
    def average_views(self, P_views, T_V=None) -> np.ndarray:
        """(n, m, 3) clouds in the viewpoint frames -> P_predict (m, 3): eq. (3) inverted, mean over views."""
        T_V = self.T_V if T_V is None else self._check_T_V(T_V)
        if T_V is None:
            raise ValueError("average_views needs the viewpoint transforms T_V")
        P_views = np.asarray(P_views, dtype=float)
        if P_views.shape != (len(T_V), self.m, 3):
            raise ValueError(f"expected clouds of shape ({len(T_V)}, {self.m}, 3), got {P_views.shape}")
        return from_viewpoints(P_views, T_V).mean(axis=0)

    def _estimate(self, P, valid, q_ref, obs, sweeps) -> np.ndarray:
        """Eq. (4): the own-link pass, then ``sweeps`` downstream sweeps (:func:`fit_kernels.estimate`)."""
        return _k.estimate(self._chain, q_ref, P, valid, obs, int(sweeps), self.downstream, self._st, self._g, self._a,
                           *self._own, self.min_points, self.max_error)

    def estimate(self, P_predict, mask=None, q_ref=None, sweeps: int | None = None) -> np.ndarray:
        """Eq. (4) joint by joint from the base on the points in ``mask`` (all by default).

        The paper's own-link pass, then ``sweeps`` (default ``self.sweeps``) downstream passes.
        """
        mask = self._check_mask(mask)
        P = self._check_predict(P_predict, mask)
        q_ref = self._check_ref(q_ref)
        ms = mask[self._perm]
        obs = self._require(ms)
        Ps = np.where(ms[:, None], P[self._perm], 0.0)
        return self._estimate(Ps, ms, q_ref, obs, self.sweeps if sweeps is None else sweeps)

    # --- optimizer (III.C) and refinement ---------------------------------------------
    def residuals(self, q, P_predict) -> np.ndarray:
        """Distance of each posed keypoint to the predicted one (m,), caller's order."""
        return np.linalg.norm(self.pose_points(q) - np.asarray(P_predict, dtype=float), axis=1)

    def _res_s(self, q, P, F=None):
        R, t = self.fk(q) if F is None else F
        return _k.residuals(R, t, self._g, self._a, P)

    def _drop_loop(self, q, P, valid, q_ref, obs):
        """Paper III.C: drop the worst points and re-estimate until the worst kept error < max_error
        (:func:`fit_kernels.drop_loop`).  Returns (q, kept, local, iterations)."""
        q = np.array(q, dtype=float)
        kept, local, it = _k.drop_loop(self._chain, q, P, valid, q_ref, obs, self._st, self._g, self._a, *self._own,
                                       self.min_points, self.max_error, self.drop_ratio, self.max_iterations,
                                       self.min_keep, self.downstream, self.reestimate_sweeps)
        return q, kept, local, int(it)

    def _refine(self, q, P, kept, obs, max_nfev: int | None = None):
        """All angles at once: robust (Cauchy) least squares over the kept points, within the limits.

        Returns (q, evaluations).  ``refine_solver='lm'`` (default) is :meth:`_refine_lm`; ``'scipy'``
        is ``scipy.optimize.least_squares`` (trust-region reflective) on the same cost, the reference
        the evaluation was first run with.  Both minimize ``sum rho(r_i^2)`` from the same start; the
        hand-written loop exists because scipy's took 4.6 ms of an 8 ms fit on 2 GHz cores for about
        6 evaluations, mostly its per-call and per-iteration overhead (the loop: 2.2 ms).
        """
        idx = np.flatnonzero(kept)
        lo, hi = self._lower.copy(), self._upper.copy()
        x0 = np.clip(q, lo, hi)
        nfev = self.refine_max_nfev if max_nfev is None else int(max_nfev)
        if self.refine_solver == "lm":
            return self._refine_lm(x0, P[idx], idx, obs, nfev)
        target = P[idx].ravel()
        cache = {}

        def evaluate(x):
            key = x.tobytes()
            if cache.get("key") != key:
                F = self.fk(x)
                cache.update(key=key, F=F, Pm=self._pose_s(F))
            return cache["F"], cache["Pm"]

        A = self.metric

        def fun(x):
            d = evaluate(x)[1][idx].ravel() - target
            return d if A is None else (d.reshape(-1, 3) @ A.T).ravel()

        def jac(x):
            F, Pm = evaluate(x)
            J = self._jac_s(F, Pm)[idx]
            if A is not None:
                J = np.einsum("ij,kjd->kid", A, J)
            return J.reshape(-1, self.dof)

        if not obs.all():  # unobserved joints stay where they are
            lo[~obs], hi[~obs] = x0[~obs] - 1e-9, x0[~obs] + 1e-9
        sol = least_squares(fun, x0, jac=jac, bounds=(lo, hi), method="trf", loss="cauchy",
                            f_scale=self.refine_scale, max_nfev=nfev,
                            xtol=self.refine_tol, ftol=self.refine_tol, gtol=self.refine_tol)
        return sol.x, sol.nfev

    def _refine_lm(self, x, target, idx, free, max_nfev: int):
        """Levenberg-Marquardt on the Cauchy cost ``0.5 s^2 sum log(1 + r^2 / s^2)`` per coordinate.

        Each iteration solves ``(J^T C J + lam diag) dx = -J^T W r`` with the Cauchy weights
        ``W = 1 / (1 + z)``, ``z = r^2 / s^2``, and the curvature ``C = max((1 - z) W^2, 0.3 W)``,
        clips to the joint limits (a joint at a limit whose descent points outwards is held there),
        and keeps the step only if the cost fell.  It stops as scipy's does: relative cost change or
        step below ``refine_tol``, or ``refine_max_nfev`` evaluations.  Unobserved joints (``free``
        False) are not moved.
        """
        A = np.eye(3) if self.metric is None else self.metric
        x, nfev = _k.refine_lm(self._chain, np.asarray(x, dtype=float), self._g[idx], self._a[idx], self._down_s[idx],
                               np.ascontiguousarray(target), A, free, self.refine_scale, self.refine_tol,
                               max_nfev, _CURV_FLOOR)
        return x, int(nfev)

    def _confidence_s(self, q, P, kept, obs):
        return _k.confidence(self._chain, np.asarray(q, dtype=float), P, kept, obs, self._st, self._g, self._a,
                             self._down_s, self.refine_scale, self.sigma_floor, self.sigma_scale, self.angle_tolerance,
                             self.min_support)

    def confidence(self, q, P_predict, kept=None) -> tuple[np.ndarray, np.ndarray]:
        """(confidence, sigma_q) per joint at q from the kept points (all by default), see the module doc."""
        kept = self._check_mask(kept)
        P = self._check_predict(P_predict, kept)
        ks = kept[self._perm]
        Ps = np.where(ks[:, None], P[self._perm], 0.0)
        return self._confidence_s(np.asarray(q, dtype=float), Ps, ks, self._counts(ks) >= self.min_points)

    def fit(self, P, mask=None, q_ref=None, mode: str | None = None, q_init=None, kept=None) -> FitResult:
        """Joint angles from ``P``: (n, m, 3) per-viewpoint clouds (needs ``T_V``) or (m, 3) P_predict.

        ``mask`` (m,) bool marks the usable points (default all); ``q_ref`` (dof,) picks the
        representative of periodic joints (default 0); ``mode`` overrides the fitter's mode.
        ``q_init`` (dof,): a seeded fit, the drop loop and refinement started there (no estimator, no wrist
        search); with ``kept`` (m,) too, the refinement (paper mode: the final sweeps) alone on those points.
        """
        mode = self.mode if mode is None else mode
        if mode not in MODES:
            raise ValueError(f"mode must be one of {MODES}, got {mode!r}")
        P = np.asarray(P, dtype=float)
        mask = self._check_mask(mask)
        if P.ndim == 3:
            if self.T_V is None:
                raise ValueError("per-viewpoint clouds (n, m, 3) need T_V; give T_V to PoseFitter or pass P_predict")
            P = self.average_views(P)
        elif P.ndim != 2:
            raise ValueError(f"expected (n, m, 3) viewpoint clouds or an (m, 3) P_predict, got shape {P.shape}")
        Ps, ms = self._sorted_cloud(P, mask)
        q_ref = self._check_ref(q_ref)
        obs = self._require(ms)

        if q_init is not None:
            q0 = np.clip(self._check_ref(q_init), self._lower, self._upper)
            if kept is not None:
                ks = self._check_mask(kept)[self._perm] & ms
                q, ks, _local, it, nfev = self._finish(q0, Ps, ks, q_ref, obs, mode, np.zeros(self.m, bool), 0)
            else:
                q, ks, _local, it, nfev = self._descend(q0, Ps, ms, q_ref, obs, mode)
        else:
            q, ks, _local, it, nfev = self._descend(self._estimate(Ps, ms, q_ref, obs, self.sweeps), Ps, ms,
                                                    q_ref, obs, mode)
            start = self._search_wrist(q, Ps, ms, obs)
            if start is not None:  # another basin of the wrist explains the cloud better: finish the fit there
                cand = self._descend(start, Ps, ms, q_ref, obs, mode)
                if self._robust_costs(cand[0], Ps, ms)[0] <= self._robust_costs(q, Ps, ms)[0]:
                    q, ks, _local, it, nfev = cand
        q = self._resolve_all(q, q_ref)
        if not obs.all():
            q = np.where(obs, q, q_ref)
        conf, sigma_q = self._confidence_s(q, Ps, ks, obs)
        r = self._res_s(q, Ps)
        r[~ms] = np.nan
        return FitResult(q=q, confidence=conf, sigma_q=sigma_q, kept=ks[self._inv], residual=r[self._inv],
                         observed=obs, iterations=it, nfev=nfev, mode=mode,
                         cost=float(self._robust_costs(q, Ps, ms)[0]))

    def costs(self, Q, P, mask=None) -> np.ndarray:
        """The refinement's robust cost of each pose of Q (k, dof) over the usable points of P_predict (m, 3), as
        ``FitResult.cost``: which of several hypotheses (the image twins, the encoder's basin) the cloud supports."""
        Ps, ms = self._sorted_cloud(P, self._check_mask(mask))
        return self._robust_costs(np.asarray(Q, dtype=float).reshape(-1, self.dof), Ps, ms)

    def _sorted_cloud(self, P, mask) -> tuple[np.ndarray, np.ndarray]:
        """P_predict (m, 3), checked, in the kernels' (link-sorted) order with its masked points zeroed, and the
        mask in that order."""
        P = self._check_predict(P, mask)
        ms = mask[self._perm]
        return np.where(ms[:, None], P[self._perm], 0.0), ms

    def _descend(self, q, Ps, ms, q_ref, obs, mode):
        """The drop loop and the refinement from q (sorted order): (q, kept, local, iterations, nfev)."""
        q, kept, local, it = self._drop_loop(q, Ps, ms, q_ref, obs)
        return self._finish(q, Ps, kept, q_ref, obs, mode, local, it)

    def _finish(self, q, Ps, kept, q_ref, obs, mode, local, it):
        q = np.array(q, dtype=float)
        nfev = 0
        if mode == "refine":
            q, nfev = self._refine(q, Ps, kept, obs)
        elif self.final_sweeps and self.downstream:
            _k.sweeps(self._chain, q, Ps, kept, q_ref, obs, self.final_sweeps, local, bool(local.any()), np.empty(0), 2,
                      self._st, self._g, self._a, self.max_error)
        return q, kept, local, it, nfev


def warm_up(metadata_path=None) -> float:
    """Compile the fit's kernels (or load them from numba's cache) by fitting a model's home cloud in each mode.

    The first fit in a fresh install compiles them (26-40 s measured on 2 cores); later processes load them from the
    cache in ``__pycache__`` in well under a second.  ``make`` runs this once after the set-up (``python -m
    armpose_ros.fitting``) and the node at its start, so no camera frame waits for the compiler.  ``metadata_path``:
    the model metadata JSON (default: the shipped model's).  Returns the seconds it took.
    """
    import time

    from .metadata import ModelMetadata
    from .paths import data_file

    t0 = time.perf_counter()
    md = ModelMetadata.load(data_file("models", "kr6r900sixx.json") if metadata_path is None else metadata_path)
    kp = md.keypoints
    fitter = PoseFitter(md.robot, kp.P_initial, kp.labels, T_V=md.T_V, allow_unobserved=True)
    for mode in MODES:
        fitter.fit(kp.P_initial, mode=mode)
    return time.perf_counter() - t0


def camera_depth_metric(T_base_camera, depth_weight: float) -> np.ndarray:
    """Residual metric for :class:`PoseFitter` that weighs the camera's depth axis by ``depth_weight``."""
    R = np.asarray(T_base_camera, dtype=float)[:3, :3]  # camera axes in the base frame
    return np.diag([1.0, 1.0, float(depth_weight)]) @ R.T


def corrupt(P: np.ndarray, rng: np.random.Generator, noise: float = 0.005, outlier_fraction: float = 0.3,
            near: tuple[float, float] = (0.05, 0.5),
            box: tuple[tuple[float, float, float], tuple[float, float, float]] = ((-1.0, -1.0, 0.0), (1.0, 1.0, 1.4))):
    """Noisy, partly corrupted copy of a clean cloud (..., m, 3): the evaluation's noise model.

    Gaussian noise of ``noise`` (m) per coordinate on every point, then a random
    ``outlier_fraction`` of the points of each cloud replaced: half by the true point displaced
    by ``near`` (m, uniform length, random direction), half by a uniform point inside the
    workspace ``box``.  Returns (noisy cloud, outlier mask).
    """
    P = np.asarray(P, dtype=float)
    out = P + rng.normal(scale=noise, size=P.shape)
    m = P.shape[-2]
    lead = P.shape[:-2]
    n_out = int(round(outlier_fraction * m))
    order = np.argsort(rng.random(lead + (m,)), axis=-1)
    is_out = np.zeros(lead + (m,), dtype=bool)
    np.put_along_axis(is_out, order[..., :n_out], True, axis=-1)
    kind = rng.random(lead + (m,)) < 0.5
    d = rng.normal(size=P.shape)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    d *= rng.uniform(*near, size=lead + (m, 1))
    lo, hi = np.asarray(box[0], dtype=float), np.asarray(box[1], dtype=float)
    far = lo + (hi - lo) * rng.random(P.shape)
    out = np.where(is_out[..., None], np.where(kind[..., None], P + d, far), out)
    return out, is_out


__all__ = ["FitResult", "PoseFitter", "MODES", "camera_depth_metric", "corrupt", "warm_up"]


if __name__ == "__main__":
    print(f"pose fit kernels ready ({warm_up():.1f} s)")
