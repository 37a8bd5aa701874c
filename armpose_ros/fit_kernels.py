"""Compiled kernels of :class:`armpose_ros.fitting.PoseFitter` (numba): its algorithm, without numpy's call overhead.

Why: a fit is about 200 points and 6 joints, so each of the several hundred small array operations of a fit cost more
in interpreter and call overhead than in arithmetic (5.4 ms a fit on 2 GHz cores, against well under 1 ms compiled).
Each kernel is the loop form of the numpy method it replaced (the maths: the docstrings below and the module
docstring of :mod:`armpose_ros.fitting`); on 2000 network clouds they gave the same kept points and iterations, and
angles within 1e-9 rad.  Compiled once and cached on disk (``cache=True``), released from the GIL
(``nogil=True``) so a fit does not hold up the node's other threads.

Conventions: points in the fitter's internal order (sorted by the joint that carries them); ``st`` (dof + 1,) the
start of each joint's own points, ``st[dof] = m``; ``g`` (m,) the frame carrying each point, 0 the base, j + 1
joint j's child link; ``a`` (m, 3) the points in that frame.  ``chain`` is :class:`Chain`.
"""
from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np
from numba import njit

_jit = njit(cache=True, nogil=True)


class Chain(NamedTuple):
    """The serial chain, C_j(q) = C_{j-1}(q) G_j Rot(u_j, q_j), and the limits."""

    GR: np.ndarray  # (dof, 3, 3) rotation of G_j
    GR_eye: np.ndarray  # (dof,) bool, G_j's rotation is exactly the identity (its product skipped)
    Gt: np.ndarray  # (dof, 3) translation of G_j
    axes: np.ndarray  # (dof, 3) unit joint axes u_j
    lower: np.ndarray  # (dof,) rad
    upper: np.ndarray  # (dof,) rad


@_jit
def _mm3(A, B):
    C = np.empty((3, 3))
    for i in range(3):
        for k in range(3):
            C[i, k] = A[i, 0] * B[0, k] + A[i, 1] * B[1, k] + A[i, 2] * B[2, k]
    return C


@_jit
def _rot(u, a):
    x, y, z = u[0], u[1], u[2]
    c, s = math.cos(a), math.sin(a)
    C = 1.0 - c
    Q = np.empty((3, 3))
    Q[0, 0] = c + x * x * C
    Q[0, 1] = x * y * C - z * s
    Q[0, 2] = x * z * C + y * s
    Q[1, 0] = y * x * C + z * s
    Q[1, 1] = c + y * y * C
    Q[1, 2] = y * z * C - x * s
    Q[2, 0] = z * x * C - y * s
    Q[2, 1] = z * y * C + x * s
    Q[2, 2] = c + z * z * C
    return Q


@_jit
def _step(chain, j, Rn, tn):
    """Joint j's frame before its rotation: (R, t) = C_{j-1} G_j."""
    t = np.empty(3)
    for i in range(3):
        t[i] = Rn[i, 0] * chain.Gt[j, 0] + Rn[i, 1] * chain.Gt[j, 1] + Rn[i, 2] * chain.Gt[j, 2] + tn[i]
    R = Rn if chain.GR_eye[j] else _mm3(Rn, chain.GR[j])
    return R, t


@_jit
def fk(chain, q):
    """Frames of the joints' child links at q: R (dof, 3, 3), t (dof, 3), base frame (``PoseFitter.fk``)."""
    dof = q.shape[0]
    R = np.empty((dof, 3, 3))
    t = np.empty((dof, 3))
    Rn, tn = np.eye(3), np.zeros(3)
    for j in range(dof):
        Rp, tn = _step(chain, j, Rn, tn)
        Rn = _mm3(Rp, _rot(chain.axes[j], q[j]))
        R[j] = Rn
        t[j] = tn
    return R, t


@_jit
def pose(R, t, g, a):
    """The points ``a`` posed by their frames ``g`` (``PoseFitter._pose_s``)."""
    k = a.shape[0]
    Pm = np.empty((k, 3))
    for i in range(k):
        f = g[i] - 1
        if f < 0:
            Pm[i] = a[i]
        else:
            for r in range(3):
                Pm[i, r] = R[f, r, 0] * a[i, 0] + R[f, r, 1] * a[i, 1] + R[f, r, 2] * a[i, 2] + t[f, r]
    return Pm


@_jit
def residuals(R, t, g, a, P):
    """Distance of each posed point to P (``PoseFitter._res_s``)."""
    Pm = pose(R, t, g, a)
    r = np.empty(len(Pm))
    for i in range(len(Pm)):
        d0, d1, d2 = Pm[i, 0] - P[i, 0], Pm[i, 1] - P[i, 1], Pm[i, 2] - P[i, 2]
        r[i] = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
    return r


@_jit
def jac(chain, R, t, Pm, down):
    """d P_i / d q_j = w_j x (P_i - o_j) for the points downstream of joint j: (k, 3, dof) (``PoseFitter._jac_s``)."""
    k, dof = Pm.shape[0], t.shape[0]
    w = np.empty((dof, 3))
    for j in range(dof):
        for i in range(3):
            w[j, i] = R[j, i, 0] * chain.axes[j, 0] + R[j, i, 1] * chain.axes[j, 1] + R[j, i, 2] * chain.axes[j, 2]
    J = np.zeros((k, 3, dof))
    for i in range(k):
        for j in range(dof):
            if down[i, j]:
                d0, d1, d2 = Pm[i, 0] - t[j, 0], Pm[i, 1] - t[j, 1], Pm[i, 2] - t[j, 2]
                J[i, 0, j] = w[j, 1] * d2 - w[j, 2] * d1
                J[i, 1, j] = w[j, 2] * d0 - w[j, 0] * d2
                J[i, 2, j] = w[j, 0] * d1 - w[j, 1] * d0
    return J


# --- angles ---------------------------------------------------------------------------------------------------------
@_jit
def resolve(theta, lo, hi, ref):
    """``PoseFitter.resolve``: the representative of theta (mod 2 pi) within [lo, hi] nearest ref, else the nearer
    limit in angular distance."""
    two_pi = 2.0 * math.pi
    k0 = math.ceil((lo - theta) / two_pi)
    k1 = math.floor((hi - theta) / two_pi)
    if k1 >= k0:
        k = min(max(np.rint((ref - theta) / two_pi), k0), k1)  # rint: half to even, as Python's round
        return theta + two_pi * k
    x = theta - lo
    d_lo = abs(x - np.rint(x / two_pi) * two_pi)
    x = theta - hi
    d_hi = abs(x - np.rint(x / two_pi) * two_pi)
    return lo if d_lo <= d_hi else hi


@_jit
def _solve_axis(chain, j, M, q_j, ref):
    """theta = atan2(S, C) of the one-axis fit from M = sum_i w_i a_i b_i^T (row-major 9 floats)."""
    u = chain.axes[j]
    uMu = 0.0
    for r in range(3):
        uMu += u[r] * (M[r, 0] * u[0] + M[r, 1] * u[1] + M[r, 2] * u[2])
    Cc = M[0, 0] + M[1, 1] + M[2, 2] - uMu
    Ss = (M[1, 2] - M[2, 1]) * u[0] + (M[2, 0] - M[0, 2]) * u[1] + (M[0, 1] - M[1, 0]) * u[2]
    if Cc * Cc + Ss * Ss <= 1e-30:  # no point off the axis: keep the angle
        return q_j
    return resolve(math.atan2(Ss, Cc), chain.lower[j], chain.upper[j], ref)


# --- pose estimator (eq. 4) and its downstream sweeps -----------------------------------------------------------------
@_jit
def own_pass(chain, q, P, w, q_ref, obs, st, g, a, own_ua, own_ap, own_ra, min_points, max_error):
    """The paper's eq. (4), in place on q: joint j from the points of its own link.

    The predicted points b_i are taken into joint j's frame before its rotation, built from
    the angles just found for joints < j (their effect undone); the model points a_i are the
    fixed home points in the frame after it.  The one-axis rotation b = Rot(u, theta) a is
    solved in closed form: theta = atan2(S, C), C = sum w a_perp . b_perp,
    S = sum w u . (a_perp x b_perp).  For this first pass, before any point has been judged,
    each point's weight is made robust with what a rotation about u cannot change: its
    distance to the axis and its height along it.  A point whose radius or height differs
    from the model's by e gets weight (r_a / r_b) / (1 + e^2 / max_error^2), which bounds the
    pull of gross outliers far from the axis; noise-free points keep weight 1 (exact result).
    A joint whose own link has fewer than min_points usable points is fitted from its
    downstream points as posed at the current q.
    """
    dof, m = q.shape[0], P.shape[0]
    s2 = max_error * max_error
    Rn, tn = np.eye(3), np.zeros(3)
    for j in range(dof):
        Rp, tp = _step(chain, j, Rn, tn)
        u = chain.axes[j]
        if obs[j]:
            n_own = 0
            for i in range(st[j], st[j + 1]):
                if w[i] != 0.0:
                    n_own += 1
            if n_own >= min_points:
                i0, i1 = st[j], st[j + 1]
                ua, ap, ra = own_ua[i0:i1], own_ap[i0:i1], own_ra[i0:i1]
            else:  # too few own points: its downstream points, as posed at the current q
                i0, i1 = st[j], m
                R, t = fk(chain, q)
                Pm = pose(R, t, g[i0:i1], a[i0:i1])
                n = i1 - i0
                ua, ap, ra = np.empty(n), np.empty((n, 3)), np.empty(n)
                for i in range(n):
                    d0, d1, d2 = Pm[i, 0] - t[j, 0], Pm[i, 1] - t[j, 1], Pm[i, 2] - t[j, 2]
                    s = 0.0
                    for c in range(3):
                        ap[i, c] = d0 * R[j, 0, c] + d1 * R[j, 1, c] + d2 * R[j, 2, c]
                        s += ap[i, c] * u[c]
                    ua[i] = s
                    ap[i, 0] -= s * u[0]
                    ap[i, 1] -= s * u[1]
                    ap[i, 2] -= s * u[2]
                    ra[i] = math.sqrt(ap[i, 0] ** 2 + ap[i, 1] ** 2 + ap[i, 2] ** 2)
            M = np.zeros((3, 3))
            bp = np.empty(3)
            for i in range(i1 - i0):
                d0, d1, d2 = P[i0 + i, 0] - tp[0], P[i0 + i, 1] - tp[1], P[i0 + i, 2] - tp[2]
                ub = 0.0
                for c in range(3):
                    bp[c] = d0 * Rp[0, c] + d1 * Rp[1, c] + d2 * Rp[2, c]
                    ub += bp[c] * u[c]
                for c in range(3):
                    bp[c] -= ub * u[c]
                rb = math.sqrt(bp[0] ** 2 + bp[1] ** 2 + bp[2] ** 2)
                e2 = (rb - ra[i]) ** 2 + (ub - ua[i]) ** 2
                wt = w[i0 + i] * ra[i] / max(rb, 1e-9) / (1.0 + e2 / s2)
                for r in range(3):
                    for c in range(3):
                        M[r, c] += ap[i, r] * wt * bp[c]
            q[j] = _solve_axis(chain, j, M, q[j], q_ref[j])
        Rn = _mm3(Rp, _rot(u, q[j]))
        tn = tp
    return q


@_jit
def group_moments(P, w, a, st):
    """Per own-link group g: sum_i w_i [1, a_i]^T [1, y_i] (dof, 4, 4), a_i in joint g's frame.

    These do not depend on q, so they are computed once per set of weights; a sweep poses them
    with the current frames (:func:`_base_moments`) instead of posing every point.
    """
    dof = st.shape[0] - 1
    G = np.zeros((dof, 4, 4))
    for j in range(dof):
        for i in range(st[j], st[j + 1]):
            wi = w[i]
            if wi == 0.0:
                continue
            G[j, 0, 0] += wi
            for c in range(3):
                G[j, 0, c + 1] += wi * P[i, c]
            for r in range(3):
                wa = wi * a[i, r]
                G[j, r + 1, 0] += wa
                for c in range(3):
                    G[j, r + 1, c + 1] += wa * P[i, c]
    return G


@_jit
def _base_moments(G, R, t, H):
    """The moments of :func:`group_moments` with the points posed by the frames (R, t), added into H (dof, 4, 4)."""
    for j in range(G.shape[0]):
        W = G[j, 0, 0]
        for c in range(4):
            H[j, 0, c] += G[j, 0, c]
        for r in range(3):
            H[j, r + 1, 0] += (R[j, r, 0] * G[j, 1, 0] + R[j, r, 1] * G[j, 2, 0] + R[j, r, 2] * G[j, 3, 0]
                               + W * t[j, r])
            for c in range(3):
                H[j, r + 1, c + 1] += (R[j, r, 0] * G[j, 1, c + 1] + R[j, r, 1] * G[j, 2, c + 1]
                                       + R[j, r, 2] * G[j, 3, c + 1] + t[j, r] * G[j, 0, c + 1])


@_jit
def sweep(chain, q, Gs, Gl, has_local, q_ref, obs, R, t):
    """One downstream pass (block coordinate descent), in place on q; returns the new frames.

    Joint j is fitted to all points on the links it moves: the model points posed with the
    current angles of the later joints, expressed in joint j's frame after its rotation (the
    later joints' effect thus removed), against the predicted points in its frame before the
    rotation (the earlier joints' new angles undone).  With M = sum_i w_i a_i b_i^T the fit is
    the closed form of :func:`_solve_axis`.  M comes from the per-link weighted moments of
    :func:`group_moments` (posed with the current frames (R, t) at q, summed over the links downstream), so a
    sweep costs O(dof) small-matrix algebra, independent of the number of points.  Points
    marked local (their moments ``Gl``, with ``has_local``) only enter their own joint's fit.
    """
    dof = q.shape[0]
    Hs = np.zeros((dof, 4, 4))
    _base_moments(Gs, R, t, Hs)
    H = np.zeros((dof, 4, 4))
    acc = np.zeros((4, 4))
    for j in range(dof - 1, -1, -1):  # the links downstream of j
        acc += Hs[j]
        H[j] = acc
    if has_local:
        _base_moments(Gl, R, t, H)
    Rs, ts = np.empty((dof, 3, 3)), np.empty((dof, 3))
    Rn, tn = np.eye(3), np.zeros(3)
    N = np.empty((3, 3))
    for j in range(dof):
        Rp, tp = _step(chain, j, Rn, tn)
        if obs[j]:
            # B_j = R_j^T (XY - t_j Y^T), c_j = R_j^T (X - W t_j) at the current frames; N = B_j - c_j tp^T
            W = H[j, 0, 0]
            for r in range(3):
                cr = 0.0
                for k in range(3):
                    cr += R[j, k, r] * (H[j, k + 1, 0] - W * t[j, k])
                for c in range(3):
                    b = 0.0
                    for k in range(3):
                        b += R[j, k, r] * (H[j, k + 1, c + 1] - t[j, k] * H[j, 0, c + 1])
                    N[r, c] = b - cr * tp[c]
            q[j] = _solve_axis(chain, j, _mm3(N, Rp), q[j], q_ref[j])
        Rn = _mm3(Rp, _rot(chain.axes[j], q[j]))
        tn = tp
        Rs[j] = Rn
        ts[j] = tn
    return Rs, ts


@_jit
def sweeps(chain, q, P, kept, q_ref, obs, n, local, has_local, r, every, st, g, a, max_error):
    """n downstream sweeps of :func:`sweep`, IRLS (Cauchy) weights from the residuals every ``every``; ``r`` the
    residuals at q (or an empty array).  Returns the residuals at the final q."""
    dof = q.shape[0]
    m = P.shape[0]
    Gs = np.zeros((dof, 4, 4))
    Gl = np.zeros((dof, 4, 4))
    R, t = fk(chain, q)
    have_r = r.shape[0] == m
    for i in range(n):
        if i == 0 or i % every == 0:
            if not have_r:
                r = residuals(R, t, g, a, P)
            w = np.empty(m)
            for k in range(m):
                w[k] = (1.0 if kept[k] else 0.0) / (1.0 + (r[k] / max_error) ** 2)
            if has_local:
                ws, wl = w.copy(), w.copy()
                for k in range(m):
                    if local[k]:
                        ws[k] = 0.0
                    else:
                        wl[k] = 0.0
                Gs = group_moments(P, ws, a, st)
                Gl = group_moments(P, wl, a, st)
            else:
                Gs = group_moments(P, w, a, st)
        R, t = sweep(chain, q, Gs, Gl, has_local, q_ref, obs, R, t)
        have_r = False
    if not have_r:
        r = residuals(R, t, g, a, P)
    return r


@_jit
def estimate(chain, q_ref, P, valid, obs, n_sweeps, downstream, st, g, a, own_ua, own_ap, own_ra, min_points,
             max_error):
    """``PoseFitter._estimate``: the own-link pass, then n_sweeps downstream sweeps."""
    q = q_ref.copy()
    w = valid.astype(np.float64)
    own_pass(chain, q, P, w, q_ref, obs, st, g, a, own_ua, own_ap, own_ra, min_points, max_error)
    if downstream and n_sweeps > 0:
        sweeps(chain, q, P, valid, q_ref, obs, n_sweeps, valid, False, np.empty(0), 1, st, g, a, max_error)
    return q


@_jit
def _protect(cand, kept, r, st, min_keep):
    """Un-drop the best candidates of a link that would keep fewer than min_keep points (the drop loop's guard)."""
    for j in range(st.shape[0] - 1):
        n_after = 0
        for i in range(st[j], st[j + 1]):
            if kept[i] and not cand[i]:
                n_after += 1
        if n_after >= min_keep:
            continue
        idx = np.flatnonzero(cand[st[j]:st[j + 1]]) + st[j]
        need = min(min_keep - n_after, len(idx))
        if need > 0:
            order = np.argsort(r[idx])
            for k in range(need):
                cand[idx[order[k]]] = False
    return cand


@_jit
def drop_loop(chain, q, P, valid, q_ref, obs, st, g, a, own_ua, own_ap, own_ra, min_points, max_error, drop_ratio,
              max_iterations, min_keep, downstream, reestimate_sweeps):
    """``PoseFitter._drop_loop`` (paper III.C), in place on q: returns (kept, local, iterations)."""
    m = P.shape[0]
    kept = valid.copy()
    it = 0
    R, t = fk(chain, q)
    r = residuals(R, t, g, a, P)
    while True:
        over = kept & (r >= max_error)
        droppable = _protect(over.copy(), kept, r, st, min_keep) if over.any() else over.copy()
        local = over & ~droppable
        if it >= max_iterations or not droppable.any():
            break
        worst = 0.0
        for i in range(m):
            if droppable[i] and r[i] > worst:
                worst = r[i]
        for i in range(m):
            if droppable[i] and r[i] >= drop_ratio * worst:
                kept[i] = False
        it += 1
        if not downstream:  # the paper's re-estimate: eq. (4) again on the kept points
            q[:] = q_ref
            own_pass(chain, q, P, kept.astype(np.float64), q_ref, obs, st, g, a, own_ua, own_ap, own_ra, min_points,
                     max_error)
            R, t = fk(chain, q)
            r = residuals(R, t, g, a, P)
            continue
        n = max(1, reestimate_sweeps)
        r = sweeps(chain, q, P, kept, q_ref, obs, n, local, local.any(), r, n, st, g, a, max_error)
    return kept, local, it


# --- refinement and confidence -------------------------------------------------------------------------------------
@_jit
def robust_costs(chain, Q, P, valid, g, a, A, scale, first, cheap):
    """A robust cost at each pose of Q (n, dof) over the valid points carried by frame ``first`` or later
    (``PoseFitter._search_wrist``): the refinement's, sum of log(1 + (A r)^2 / s^2) over the coordinates, or with
    ``cheap`` a Geman-McClure screen, sum of d / (d + s^2) with d = |A r|^2 per point (no logarithm: 5x faster)."""
    s2 = scale * scale
    out = np.zeros(Q.shape[0])
    for k in range(Q.shape[0]):
        R, t = fk(chain, Q[k])
        cost = 0.0
        for i in range(a.shape[0]):
            f = g[i] - 1
            if not valid[i] or g[i] < first:
                continue
            d = 0.0
            e0 = (R[f, 0, 0] * a[i, 0] + R[f, 0, 1] * a[i, 1] + R[f, 0, 2] * a[i, 2] + t[f, 0] - P[i, 0]) if f >= 0 \
                else a[i, 0] - P[i, 0]
            e1 = (R[f, 1, 0] * a[i, 0] + R[f, 1, 1] * a[i, 1] + R[f, 1, 2] * a[i, 2] + t[f, 1] - P[i, 1]) if f >= 0 \
                else a[i, 1] - P[i, 1]
            e2 = (R[f, 2, 0] * a[i, 0] + R[f, 2, 1] * a[i, 1] + R[f, 2, 2] * a[i, 2] + t[f, 2] - P[i, 2]) if f >= 0 \
                else a[i, 2] - P[i, 2]
            for c in range(3):
                v = A[c, 0] * e0 + A[c, 1] * e1 + A[c, 2] * e2
                if cheap:
                    d += v * v
                else:
                    cost += math.log1p(v * v / s2)
            if cheap:
                cost += d / (d + s2)
        out[k] = cost
    return out


@_jit
def _lm_evaluate(chain, x, g, a, target, A, s2):
    R, t = fk(chain, x)
    Pm = pose(R, t, g, a)
    k = Pm.shape[0]
    r = np.empty(3 * k)
    cost = 0.0
    for i in range(k):
        d0, d1, d2 = Pm[i, 0] - target[i, 0], Pm[i, 1] - target[i, 1], Pm[i, 2] - target[i, 2]
        for c in range(3):
            v = A[c, 0] * d0 + A[c, 1] * d1 + A[c, 2] * d2
            r[3 * i + c] = v
            cost += math.log1p(v * v / s2)
    return R, t, Pm, r, 0.5 * s2 * cost


@_jit
def refine_lm(chain, x, g, a, down, target, A, free, scale, tol, max_nfev, curv_floor):
    """``PoseFitter._refine_lm``: Levenberg-Marquardt on the Cauchy cost over the kept points; returns (x, nfev)."""
    dof = x.shape[0]
    s2 = scale * scale
    lo, hi = chain.lower, chain.upper
    R, t, Pm, r, cost = _lm_evaluate(chain, x, g, a, target, A, s2)
    nfev, lam = 1, 1e-3
    while nfev < max_nfev:
        J0 = jac(chain, R, t, Pm, down)
        k = Pm.shape[0]
        J = np.empty((3 * k, dof))
        for i in range(k):
            for c in range(3):
                for j in range(dof):
                    J[3 * i + c, j] = A[c, 0] * J0[i, 0, j] + A[c, 1] * J0[i, 1, j] + A[c, 2] * J0[i, 2, j]
        z = r * r / s2
        w = 1.0 / (1.0 + z)
        gr = J.T @ (w * r)
        act = np.empty(dof, np.bool_)
        gmax = 0.0
        for j in range(dof):
            act[j] = free[j] and not ((x[j] <= lo[j] and gr[j] > 0) or (x[j] >= hi[j] and gr[j] < 0))
            if act[j]:
                gmax = max(gmax, abs(gr[j]))
        if not act.any() or gmax <= tol * max(cost, 1e-300):
            break
        h = np.maximum((1.0 - z) * w * w, curv_floor * w)
        ia = np.flatnonzero(act)
        Ja = np.ascontiguousarray(J[:, ia])
        H = (Ja.T * h) @ Ja
        D = np.maximum(np.diag(H).copy(), 1e-12)
        ga = gr[ia]
        accepted = False
        while nfev < max_nfev:
            step = np.zeros(dof)
            step[ia] = np.linalg.solve(H + lam * np.diag(D), -ga)
            x_new = np.minimum(np.maximum(x + step, lo), hi)
            R2, t2, Pm2, r2, cost2 = _lm_evaluate(chain, x_new, g, a, target, A, s2)
            nfev += 1
            if cost2 < cost:
                accepted = True
                break
            lam *= 10.0
        if not accepted:
            break
        dcost, dx = cost - cost2, np.linalg.norm(x_new - x)
        x, R, t, Pm, r, cost = x_new, R2, t2, Pm2, r2, cost2
        lam = max(lam * 0.1, 1e-9)
        if dcost <= tol * cost or dx <= tol * (tol + np.linalg.norm(x)):
            break
    return x, nfev


@_jit
def confidence(chain, q, P, kept, obs, st, g, a, down, scale, sigma_floor, sigma_scale, angle_tolerance,
               min_support):
    """``PoseFitter._confidence_s``: (confidence, sigma_q) per joint from the kept points' Cauchy weights."""
    m, dof = P.shape[0], q.shape[0]
    R, t = fk(chain, q)
    Pm = pose(R, t, g, a)
    s2 = scale * scale
    w = np.zeros(m)
    r2 = np.zeros(m)
    for i in range(m):
        if kept[i]:
            d0, d1, d2 = Pm[i, 0] - P[i, 0], Pm[i, 1] - P[i, 1], Pm[i, 2] - P[i, 2]
            r2[i] = d0 * d0 + d1 * d1 + d2 * d2
            w[i] = 1.0 / (1.0 + r2[i] / s2)
    sw = w.sum()
    sigma = sigma_floor if sw <= 0 else max(sigma_floor, math.sqrt((w @ r2) / (3.0 * sw)))
    J = jac(chain, R, t, Pm, down)
    Hm = np.zeros((dof, dof))
    for i in range(m):
        if w[i] == 0.0:
            continue
        for c in range(3):
            for j in range(dof):
                v = J[i, c, j] * w[i]
                if v != 0.0:
                    for k in range(dof):
                        Hm[j, k] += v * J[i, c, k]
    eps = 1e-12 + 1e-10 * np.trace(Hm)
    cov = sigma * sigma * np.linalg.inv(Hm + eps * np.eye(dof))
    sigma_q = np.empty(dof)
    conf = np.empty(dof)
    tail = 0.0  # n_eff: the robust weight of the points on the links joint j moves
    n_eff = np.zeros(dof)
    for j in range(dof - 1, -1, -1):
        for i in range(st[j], st[j + 1]):
            tail += w[i]
        n_eff[j] = tail
    for j in range(dof):
        sigma_q[j] = math.sqrt(max(cov[j, j], 0.0)) * sigma_scale[j]
        c = math.erf(angle_tolerance[j] / (math.sqrt(2.0) * max(sigma_q[j], 1e-300)))
        c *= min(1.0, n_eff[j] / min_support)
        conf[j] = min(max(c, 0.0), 1.0) if obs[j] else 0.0
    return conf, sigma_q
