"""Pose estimator, optimizer, refinement and confidence (armpose_ros.fitting, paper III.B-C)."""
import numpy as np
import pytest

from armpose_ros.fitting import FitResult, PoseFitter, corrupt
from armpose_ros.viewpoints import default_viewpoints, stack_T_V, to_viewpoints

DEG = np.pi / 180


def wrap(a):
    return np.remainder(a + np.pi, 2 * np.pi) - np.pi


@pytest.fixture(scope="module", params=["none", "gripper"])
def kp(request):
    """A deterministic keypoint set: 30 well spread points per moving link, 4 on the base."""
    from offline.sim.reduction import farthest_points
    from offline.sim.robot_mesh import kr6

    desc, _tool, cloud = kr6(request.param)
    m = desc.model
    idx = []
    for link in np.unique(cloud.labels):
        s = np.flatnonzero(cloud.labels == link)
        idx.append(s[farthest_points(cloud.P_initial[s], 4 if m.link_joint[link] < 0 else 30)])
    idx = np.sort(np.concatenate(idx))
    return request.param, m, cloud.P_initial[idx], cloud.labels[idx]


def poses(m, n, rng, wide=False):
    """Random poses within the limits; joints 4 and 6 within +-180 deg unless ``wide`` (see estimate docs)."""
    q = m.random_poses(n, rng)
    if not wide:
        q[:, 3] = rng.uniform(-np.pi, np.pi, n) * 0.999
        q[:, 5] = rng.uniform(-np.pi, np.pi, n) * 0.999
    return q


def test_posed_points_and_jacobian_match_the_kinematics(kp, rng):
    _tool, m, P0, lab = kp
    f = PoseFitter(m, P0, lab)
    q = m.random_poses(3, rng)
    for qi in q:
        np.testing.assert_allclose(f.pose_points(qi), m.pose_points(qi, P0, lab), atol=1e-12)
        J = f.jacobian(qi)
        h = 1e-6
        num = np.stack([(f.pose_points(qi + h * e) - f.pose_points(qi - h * e)) / (2 * h) for e in np.eye(6)], -1)
        np.testing.assert_allclose(J, num, atol=1e-7)


@pytest.mark.parametrize("mode", ["paper", "refine"])
def test_noise_free_recovery(kp, rng, mode):
    _tool, m, P0, lab = kp
    f = PoseFitter(m, P0, lab, mode=mode)
    q = poses(m, 40, rng)
    P = m.pose_points(q, P0, lab)
    for qi, Pi in zip(q, P, strict=True):
        res = f.fit(Pi)
        assert isinstance(res, FitResult) and res.mode == mode
        assert np.abs(res.q - qi).max() < 1e-6, (qi, res.q)
        assert res.kept.all() and res.iterations == 0
        assert np.all(m.in_limits(res.q))
    # the estimator alone, and the paper's own-link estimator, are exact too
    assert np.abs(f.estimate(P[0]) - q[0]).max() < 1e-6
    strict = PoseFitter(m, P0, lab, mode=mode, downstream=False)
    assert np.abs(strict.fit(P[1]).q - q[1]).max() < 1e-6


def test_periodic_joints_follow_q_ref(kp, rng):
    """Joint 6 (+-350 deg) and joint 4 (+-185 deg) beyond +-180: the representative nearest q_ref."""
    _tool, m, P0, lab = kp
    f = PoseFitter(m, P0, lab)
    q = poses(m, 1, rng)[0]
    q[3], q[5] = np.radians(183.0), np.radians(-300.0)
    P = m.pose_points(q, P0, lab)
    near = f.fit(P, q_ref=q + 0.4).q
    assert np.abs(near - q).max() < 1e-6
    default = f.fit(P).q  # q_ref = 0: the same pose, angles in [-180, 180]
    np.testing.assert_allclose(default[[3, 5]], wrap(q[[3, 5]]), atol=1e-6)
    np.testing.assert_allclose(f.pose_points(default), P, atol=1e-9)


def test_resolve_wraps_and_clips(kr6_model):
    lab = np.repeat(np.arange(1, 8), 4)
    f = PoseFitter(kr6_model, np.random.default_rng(0).normal(size=(len(lab), 3)), lab)
    lo, hi = np.degrees(kr6_model.lower), np.degrees(kr6_model.upper)
    assert np.isclose(np.degrees(f.resolve(np.radians(175.0), 0)), hi[0])  # joint 1 +-170: clipped
    assert np.isclose(np.degrees(f.resolve(np.radians(-179.0), 0)), lo[0])
    assert np.isclose(np.degrees(f.resolve(np.radians(170.0), 1)), -190.0)  # joint 2 [-190, 45]: wrapped
    assert np.isclose(np.degrees(f.resolve(np.radians(100.0), 1)), 45.0)  # nearer 45 than -190 (= 170)
    assert np.isclose(np.degrees(f.resolve(np.radians(100.0), 5, np.radians(-200.0))), -260.0)
    assert np.isclose(np.degrees(f.resolve(np.radians(100.0), 5)), 100.0)


def test_viewpoint_clouds_are_averaged(kp, rng):
    _tool, m, P0, lab = kp
    T_V = stack_T_V(default_viewpoints(4))
    f = PoseFitter(m, P0, lab, T_V=T_V)
    q = poses(m, 1, rng)[0]
    P = m.pose_points(q, P0, lab)
    views = to_viewpoints(P, T_V)  # (4, m, 3), each in its camera frame
    noisy = views + rng.normal(scale=0.005, size=views.shape)
    avg = f.average_views(noisy)
    np.testing.assert_allclose(f.average_views(views), P, atol=1e-12)
    # averaging 4 independent views halves the noise
    assert np.sqrt(np.mean((avg - P) ** 2)) < 0.6 * 0.005
    assert np.abs(f.fit(views).q - q).max() < 1e-6


def accuracy(m, P0, lab, n, rng, **kw):
    q = poses(m, n, rng, wide=True)
    clouds, _ = corrupt(m.pose_points(q, P0, lab), rng, noise=0.005, outlier_fraction=0.3)
    out = {}
    for mode in ("paper", "refine"):
        f = PoseFitter(m, P0, lab, mode=mode, **kw)
        E = np.array([wrap(f.fit(c, q_ref=qi).q - qi) for c, qi in zip(clouds, q, strict=True)])
        out[mode] = np.degrees(np.sqrt(np.mean(E ** 2, axis=0)))
    return out


def test_noise_and_outliers_joints_1_to_3_under_one_degree(kp):
    """5 mm noise, 30 % outliers, 100 poses (the 500-pose figure is in benchmarks/fitting.py)."""
    _tool, m, P0, lab = kp
    rmse = accuracy(m, P0, lab, 100, np.random.default_rng(7))
    for mode in ("paper", "refine"):
        assert np.all(rmse[mode][:3] < 1.0), (mode, rmse[mode])
        assert np.all(rmse[mode][3:5] < 3.0), (mode, rmse[mode])
    # the joint refinement is at least as accurate as the paper's mode (joints 1-3 together)
    assert rmse["refine"][:3].sum() <= rmse["paper"][:3].sum() * 1.02, rmse
    # without the downstream sweeps (the paper's own-link estimator only) joints 4-6 are far worse
    strict = accuracy(m, P0, lab, 30, np.random.default_rng(7), downstream=False)["paper"]
    assert strict[3:].mean() > 1.5 * rmse["paper"][3:].mean()


def wrist_case(kp, n, rng):
    _tool, m, P0, lab = kp
    q = poses(m, n, rng)
    clouds, _ = corrupt(m.pose_points(q, P0, lab), rng, noise=0.005, outlier_fraction=0.1)
    wrist = np.isin(m.link_joint[lab], [4, 5])  # link_5, link_6 (with the tool)
    return m, P0, lab, q, clouds, wrist


@pytest.mark.parametrize("mode", ["paper", "refine"])
def test_corrupted_wrist_keeps_joints_1_to_3_and_lowers_confidence(kp, mode):
    m, P0, lab, q, clouds, wrist = wrist_case(kp, 20, np.random.default_rng(3))
    rng = np.random.default_rng(4)
    clouds[:, wrist] = rng.uniform([-1, -1, 0], [1, 1, 1.4], size=(len(q), wrist.sum(), 3))
    f = PoseFitter(m, P0, lab, mode=mode)
    res = [f.fit(c) for c in clouds]
    E = np.degrees(np.array([wrap(r.q - qi) for r, qi in zip(res, q, strict=True)]))
    C = np.array([r.confidence for r in res])
    assert np.sqrt(np.mean(E[:, :3] ** 2, axis=0)).max() < 1.0
    assert C[:, :3].min() > 0.9
    assert C[:, 4:].max() < 0.2, C[:, 4:]
    assert C[:, 4:].mean(axis=0).max() < 0.25 * C[:, :3].mean(axis=0).min()
    # the clean case for contrast: the wrist joints are confident when seen
    clean = f.fit(m.pose_points(q[0], P0, lab) + rng.normal(scale=0.005, size=P0.shape))
    assert clean.confidence[:3].min() > 0.9 and clean.confidence[4] > 0.5


def test_missing_wrist_is_an_error_or_unobserved(kp):
    m, P0, lab, q, clouds, wrist = wrist_case(kp, 10, np.random.default_rng(5))
    clouds[:, wrist] = np.nan  # not predicted / not visible
    f = PoseFitter(m, P0, lab)
    with pytest.raises(ValueError, match="NaN"):
        f.fit(clouds[0])
    with pytest.raises(ValueError, match=r"joint_a5.*joint_a6|too few"):
        f.fit(clouds[0], mask=~wrist)
    g = PoseFitter(m, P0, lab, allow_unobserved=True)
    for c, qi in zip(clouds, q, strict=True):
        r = g.fit(c, mask=~wrist)
        assert list(r.observed) == [True] * 4 + [False] * 2
        assert np.all(r.confidence[4:] == 0.0) and r.confidence[:3].min() > 0.9
        assert np.all(r.q[4:] == 0.0)  # q_ref, flagged, never a fitted-looking angle
        assert np.abs(np.degrees(wrap(r.q[:3] - qi[:3]))).max() < 2.0
        assert np.isnan(r.residual[wrist]).all() and not r.kept[wrist].any()


def test_optimizer_drops_outliers_until_below_threshold(kp, rng):
    _tool, m, P0, lab = kp
    q = poses(m, 1, rng)[0]
    cloud, is_out = corrupt(m.pose_points(q, P0, lab), rng, noise=0.002, outlier_fraction=0.3)
    for ratio in (1.0, 0.3):  # 1.0: the paper's one point at a time
        f = PoseFitter(m, P0, lab, mode="paper", drop_ratio=ratio, max_error=0.02, max_iterations=200)
        r = f.fit(cloud)
        assert r.iterations > 0
        assert r.residual[r.kept].max() < 0.02
        assert not np.any(r.kept & is_out & (np.linalg.norm(cloud - m.pose_points(q, P0, lab), axis=1) > 0.05))
        assert np.abs(np.degrees(wrap(r.q[:3] - q[:3]))).max() < 0.5
    assert PoseFitter(m, P0, lab, drop_ratio=1.0, max_iterations=200).fit(cloud).iterations > r.iterations


def test_bare_flange_joint_6_is_less_confident(rng):
    from offline.sim.robot_mesh import kr6

    conf = {}
    for tool in ("none", "gripper"):
        desc, _t, cloud = kr6(tool)
        m = desc.model
        idx = np.sort(np.concatenate([np.flatnonzero(cloud.labels == lk)[::7] for lk in np.unique(cloud.labels)]))
        idx = idx[(m.link_joint[cloud.labels[idx]] >= 0)]
        P0, lab = cloud.P_initial[idx], cloud.labels[idx]
        f = PoseFitter(m, P0, lab)
        q = poses(m, 10, np.random.default_rng(11))
        P = m.pose_points(q, P0, lab)
        conf[tool] = np.mean([f.fit(p + rng.normal(scale=0.005, size=p.shape)).confidence for p in P], axis=0)
    assert conf["none"][5] < conf["gripper"][5] - 0.2, conf
    assert conf["none"][:3].min() > 0.9 and conf["gripper"][:3].min() > 0.9


def test_sigma_scale_widens_sigma_q_and_lowers_the_confidence(kp, rng):
    """The calibration factor multiplies sigma_q per joint and the confidence follows: the same fit, less sure."""
    from scipy.special import erf

    _tool, m, P0, lab = kp
    P = m.pose_points(poses(m, 1, rng)[0], P0, lab) + rng.normal(scale=0.005, size=P0.shape)
    base = PoseFitter(m, P0, lab).fit(P)
    scale = np.array([8.0, 8.0, 6.0, 1.0, 1.0, 1.0])
    cal = PoseFitter(m, P0, lab, sigma_scale=scale).fit(P)
    np.testing.assert_allclose(cal.q, base.q)
    np.testing.assert_allclose(cal.sigma_q, base.sigma_q * scale, rtol=1e-9)
    np.testing.assert_allclose(cal.confidence[3:], base.confidence[3:])
    assert np.all(cal.confidence[:3] < base.confidence[:3])
    # the confidence is the Gaussian probability of |error| < tolerance under the scaled sigma (support aside)
    tol = PoseFitter(m, P0, lab).angle_tolerance
    expect = erf(tol / (np.sqrt(2) * cal.sigma_q))
    assert np.all(cal.confidence <= expect + 1e-12)
    for bad in (0.0, -1.0, np.nan, [1.0, 2.0]):
        with pytest.raises(ValueError, match="sigma_scale"):
            PoseFitter(m, P0, lab, sigma_scale=bad)


def test_invalid_input_is_a_clear_error(kp):
    _tool, m, P0, lab = kp
    f = PoseFitter(m, P0, lab)
    P = m.pose_points(np.zeros(6), P0, lab)
    n = len(P0)
    bad = P.copy()
    bad[5, 1] = np.inf
    cases = [(bad, "NaN or inf"), (P[:-1], rf"\({n}, 3\)"), (P[:, :2], "shape"), (P[None, None], "expected"),
             (P[None], "need T_V"), (np.zeros((0, 3)), "shape")]
    for arr, msg in cases:
        with pytest.raises(ValueError, match=msg):
            f.fit(arr)
    with pytest.raises(ValueError, match="mask"):
        f.fit(P, mask=np.ones(n))  # not boolean
    keep_two = np.ones(n, dtype=bool)
    keep_two[np.flatnonzero(m.link_joint[lab] == 5)[2:]] = False
    with pytest.raises(ValueError, match="joint_a6"):
        f.fit(P, mask=keep_two)
    with pytest.raises(ValueError, match="q_ref"):
        f.fit(P, q_ref=np.zeros(5))
    with pytest.raises(ValueError, match="mode"):
        f.fit(P, mode="magic")
    g = PoseFitter(m, P0, lab, T_V=stack_T_V(default_viewpoints(4)))
    with pytest.raises(ValueError, match="clouds of shape"):
        g.fit(np.zeros((3, n, 3)))
    with pytest.raises(ValueError, match="NaN"):
        g.fit(np.full((4, n, 3), np.nan))
    for args, msg in [((P0[:, :2], lab), "P_initial"), ((P0, lab[:-1]), "labels"), ((P0, lab + 100), "index"),
                      ((np.where(np.isin(np.arange(n), [0]), np.nan, 1.0)[:, None] * P0, lab), "NaN"),
                      ((P0[m.link_joint[lab] < 5], lab[m.link_joint[lab] < 5]), "joint_a6")]:
        with pytest.raises(ValueError, match=msg):
            PoseFitter(m, *args)
    with pytest.raises(ValueError, match="T_V"):
        PoseFitter(m, P0, lab, T_V=np.eye(4))


def test_depth_metric_resists_noise_along_the_camera_axis(kp, rng):
    """Monocular clouds err most along the camera's depth axis; the metric that down-weights it fits better."""
    from armpose_ros.camera import CameraModel
    from armpose_ros.fitting import camera_depth_metric
    from armpose_ros.paths import data_file

    _tool, m, P0, lab = kp
    T = CameraModel.from_yaml(data_file("config", "camera.yaml")).T_base_camera
    A = camera_depth_metric(T, 0.2)
    np.testing.assert_allclose(A @ T[:3, 2], [0, 0, 0.2], atol=1e-12)  # the optical axis, scaled
    np.testing.assert_allclose(A @ T[:3, 0], [1, 0, 0], atol=1e-12)
    plain = PoseFitter(m, P0, lab, mode="refine")
    weighted = PoseFitter(m, P0, lab, mode="refine", residual_metric=A)
    q = poses(m, 20, rng)
    err_plain, err_weighted = [], []
    for qi in q:
        P = m.pose_points(qi, P0, lab)
        P = P + rng.normal(scale=0.04, size=(len(P), 1)) * T[:3, 2] + rng.normal(scale=0.003, size=P.shape)
        err_plain.append(np.abs(wrap(plain.fit(P).q - qi))[:3].max())
        err_weighted.append(np.abs(wrap(weighted.fit(P).q - qi))[:3].max())
    assert np.median(err_weighted) < 0.7 * np.median(err_plain), (np.median(err_weighted), np.median(err_plain))
    # noise-free clouds are still recovered exactly
    P = m.pose_points(q[0], P0, lab)
    assert np.abs(weighted.fit(P).q - q[0]).max() < 1e-6


@pytest.mark.parametrize("metric", [False, True])
def test_lm_refinement_reaches_the_scipy_reference(kp, rng, metric):
    """The hand-written refinement minimizes the same Cauchy cost as scipy's least_squares, from the same start."""
    from armpose_ros.camera import CameraModel
    from armpose_ros.fitting import camera_depth_metric
    from armpose_ros.paths import data_file

    _tool, m, P0, lab = kp
    A = camera_depth_metric(CameraModel.from_yaml(data_file("config", "camera.yaml")).T_base_camera, 0.3) \
        if metric else None
    fits = {s: PoseFitter(m, P0, lab, mode="refine", residual_metric=A, refine_solver=s) for s in ("lm", "scipy")}
    f = fits["lm"]
    q = poses(m, 40, rng)
    worse, diff = [], []
    for qi in q:
        P, _ = corrupt(m.pose_points(qi, P0, lab), rng)
        ps = P[f._perm]
        ms = np.ones(len(P), bool)
        obs = f._require(ms)
        q0, kept, _local, _it = f._drop_loop(f._estimate(ps, ms, np.zeros(6), obs, f.sweeps), ps, ms, np.zeros(6), obs)
        idx = np.flatnonzero(kept)
        cost = {}
        out = {}
        for s, fs in fits.items():
            x, nfev = fs._refine(q0, ps, kept, obs)
            assert 1 <= nfev <= fs.refine_max_nfev
            assert np.all(x >= fs._lower) and np.all(x <= fs._upper)
            d = fs._pose_s(fs.fk(x))[idx] - ps[idx]
            r = (d if A is None else d @ A.T).ravel()
            cost[s] = np.log1p(r * r / fs.refine_scale ** 2).sum()
            out[s] = x
        worse.append(cost["lm"] / cost["scipy"] - 1)
        diff.append(np.abs(out["lm"] - out["scipy"]).max())
    assert max(worse) < 1e-3, max(worse)  # never a worse optimum than the reference
    assert np.median(diff) < 1e-3 * DEG * 10, np.median(diff)  # and the same angles (0.01 deg)
    assert np.mean(np.array(diff) < 0.05 * DEG) >= 0.9, np.array(diff) / DEG


def test_lm_refinement_holds_unobserved_joints_and_limits(kp, rng):
    _tool, m, P0, lab = kp
    f = PoseFitter(m, P0, lab, mode="refine")
    qi = poses(m, 1, rng)[0]
    P = m.pose_points(qi, P0, lab)[f._perm]
    kept = np.ones(len(P), bool)
    obs = np.array([True, True, True, True, False, False])
    start = np.clip(qi + 0.05, f._lower, f._upper)
    x, _ = f._refine(start, P, kept, obs)
    np.testing.assert_array_equal(x[~obs], start[~obs])  # unobserved joints do not move
    assert np.abs(wrap(x[:4] - qi[:4])).max() < 0.02  # the others find the pose
    # a pose beyond a limit is fitted at the limit, not past it
    q_out = m.upper.astype(float).copy() * 0.5
    q_out[1] = m.upper[1] + 0.3
    Pout = m.pose_points(q_out, P0, lab)[f._perm]
    x, _ = f._refine(np.clip(q_out, f._lower, f._upper) - 0.05, Pout, kept, np.ones(6, bool))
    assert x[1] == pytest.approx(m.upper[1])


def test_refine_solver_is_checked(kp):
    _tool, m, P0, lab = kp
    with pytest.raises(ValueError, match="refine_solver"):
        PoseFitter(m, P0, lab, refine_solver="newton")


def test_warm_up_compiles_the_kernels_and_the_shipped_home_cloud_fits_at_home():
    from armpose_ros import fit_kernels
    from armpose_ros.fitting import warm_up
    from armpose_ros.metadata import ModelMetadata
    from armpose_ros.paths import data_file

    assert warm_up() > 0
    for kernel in (fit_kernels.estimate, fit_kernels.drop_loop, fit_kernels.refine_lm, fit_kernels.confidence,
                   fit_kernels.sweeps):
        assert kernel.signatures, f"{kernel.__name__} was not compiled by the warm-up"
    md = ModelMetadata.load(data_file("models", "kr6r900sixx.json"))
    f = PoseFitter(md.robot, md.keypoints.P_initial, md.keypoints.labels)
    for mode in ("paper", "refine"):
        res = f.fit(md.keypoints.P_initial, mode=mode)
        np.testing.assert_allclose(res.q, 0.0, atol=1e-9)
        assert res.kept.all() and np.nanmax(res.residual) < 1e-9


def test_the_wrist_search_finds_the_wrists_basin_from_a_wrong_start(kp, rng):
    """From a pose whose wrist is 120 deg off, the search over the grid of joints 4-6 lands in the true wrist's basin
    (or its twin, the same flange) on a noise-free cloud, and the fit finishes there: exact."""
    _tool, m, P0, lab = kp
    f = PoseFitter(m, P0, lab, wrist_search=4)
    for q in poses(m, 5, rng):
        P = f.pose_points(q)
        ms = np.ones(len(P), bool)[f._perm]
        Ps = P[f._perm]
        wrong = q.copy()
        wrong[3:] = wrap(q[3:] + np.radians([120.0, 0.0, -120.0]))
        found = f._search_wrist(wrong, Ps, ms, f._require(ms))
        assert found is not None
        cands = [q] + ([m.wrist_flip(q)] if m.has_wrist_flip and m.wrist_flip(q) is not None else [])
        # the search's short refinements find the basin (within 15 deg); the fit's own refinement converges in it
        assert min(np.abs(wrap(found[3:] - c[3:])).max() for c in cands) < np.radians(15.0)
        q_fit = f._descend(found, Ps, ms, np.zeros(6), f._require(ms), "refine")[0]
        assert min(np.abs(wrap(q_fit[3:] - c[3:])).max() for c in cands) < np.radians(0.1)


def test_the_wrist_search_never_raises_the_fits_robust_cost(kp):
    """On corrupted clouds the search keeps another basin only where it explains the cloud better."""
    _tool, m, P0, lab = kp
    on, off = PoseFitter(m, P0, lab, wrist_search=4), PoseFitter(m, P0, lab, wrist_search=0)
    r = np.random.default_rng(11)
    for q in poses(m, 20, r):
        P = corrupt(on.pose_points(q), r, noise=0.01, outlier_fraction=0.3)[0]
        a, b = on.fit(P), off.fit(P)
        ms = np.ones(len(P), bool)[on._perm]
        Ps = P[on._perm]
        assert on._robust_costs(a.q, Ps, ms)[0] <= on._robust_costs(b.q, Ps, ms)[0] + 1e-9
    with pytest.raises(ValueError, match="wrist_search"):
        PoseFitter(m, P0, lab, wrist_search=-1)


def test_a_fits_cost_is_the_cost_of_its_pose_and_a_wrong_pose_costs_more(kp, rng):
    """FitResult.cost and PoseFitter.costs are the same robust cost over every usable point, so fits from different
    starts (blind, seeded at an encoder) and other hypotheses (image twins) can be compared on one cloud."""
    _tool, m, P0, lab = kp
    f = PoseFitter(m, P0, lab)
    for q in poses(m, 4, rng):
        P = corrupt(f.pose_points(q), rng, noise=0.005, outlier_fraction=0.2)[0]
        mask = np.ones(len(P), bool)
        mask[::7] = False  # masked points count in neither
        res = f.fit(np.where(mask[:, None], P, np.nan), mask=mask)
        wrong = res.q.copy()
        wrong[0] += np.radians(10.0)
        c = f.costs(np.stack([res.q, wrong]), np.where(mask[:, None], P, 0.0), mask)
        assert c[0] == pytest.approx(res.cost, rel=1e-9) and c[1] > c[0]
        assert f.costs(res.q, P)[0] != pytest.approx(res.cost, rel=1e-6)  # all points: another sum
