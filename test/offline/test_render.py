"""MuJoCo renderer: image size, camera geometry, masks vs projected P_ref, visibility, determinism."""
import numpy as np
import pytest

from armpose_ros.camera import CameraModel, look_at

pytestmark = pytest.mark.filterwarnings("ignore::DeprecationWarning")


@pytest.fixture(scope="module")
def setup():
    from offline.sim.datagen import prepare
    from offline.sim.randomization import load_config

    return prepare(load_config(None))  # built-in defaults = config/datagen.yaml


@pytest.fixture(scope="module")
def gen(setup):
    from offline.sim.datagen import SampleGenerator

    g = SampleGenerator(setup, seed=7)
    yield g
    g.close()


def test_image_has_configured_size(gen, setup):
    item = gen.make(0, return_depth=True)
    W, H = setup.cfg.render.width, setup.cfg.render.height
    assert item["image"].shape == (H, W, 3) and item["image"].dtype == np.uint8
    assert item["mask"].shape == (H, W) and item["mask"].dtype == np.uint8
    assert item["depth"].shape == (H, W) and item["depth"].dtype == np.float32
    assert item["mask"].max() <= 8 and (item["mask"] > 0).any()
    assert item["visibility"].shape == (7,) and ((item["visibility"] >= 0) & (item["visibility"] <= 1)).all()
    # robot pixels have finite depth; a non-square renderer renders what it is asked for
    assert np.isfinite(item["depth"][(item["mask"] >= 1) & (item["mask"] <= 7)]).all()


def test_non_square_render_and_size_checks():
    from offline.sim.render import SceneRenderer, default_scene

    K = np.array([[70.0, 0, 41.3], [0, 70.0, 44.8], [0, 0, 1]])
    cam = CameraModel(96, 80, K, np.zeros(5), look_at([2.5, 1.0, 1.2], [0, 0, 0.5]))
    with SceneRenderer(96, 80, "gripper") as r:
        f = r.render(np.zeros(6), cam, default_scene())
        assert f.rgb.shape == (80, 96, 3) and f.mask.shape == (80, 96)
        with pytest.raises(ValueError, match="renders 96x80"):
            r.render(np.zeros(6), CameraModel(64, 64, K, np.zeros(5), cam.T_base_camera))
    with pytest.raises(ValueError, match="positive"):
        SceneRenderer(0, 64)


def test_projection_geometry_is_exact(gen):
    """A small sphere's mask centroid sits on its projected centre (sub-pixel, off-centre
    principal point) and the depth buffer gives metres along the optical axis."""
    from offline.sim.render import MASK_DISTRACTOR, Distractor, default_scene

    r = gen.renderer
    K = np.array([[95.0, 0, 57.3], [0, 95.0, 70.8], [0, 0, 1]])
    cam = CameraModel(r.width, r.height, K, np.zeros(0), look_at([2.5, 1.0, 1.2], [0, 0, 0.5]))
    rng = np.random.default_rng(0)
    errs, derr = [], []
    for _ in range(6):
        c = np.array([0.7, 0.9, 0.8]) + rng.uniform(-0.3, 0.3, 3)
        sc = default_scene()
        sc.distractors = [Distractor("sphere", (0.06,), c, rgba=(1, 0, 0, 1))]
        f = r.render(np.radians([90, -90, 0, 0, 0, 0]), cam, sc)
        ys, xs = np.nonzero(f.mask == MASK_DISTRACTOR)
        uv = cam.project(c[None]).uv[0]
        errs.append([xs.mean() - uv[0], ys.mean() - uv[1]])
        pc = cam.to_camera(c[None])[0]
        expected = pc[2] * (1 - 0.06 / np.linalg.norm(pc))  # front of the sphere on the ray through its centre
        derr.append(f.depth[int(round(uv[1])), int(round(uv[0]))] - expected)
    errs = np.array(errs)
    assert np.abs(errs.mean(0)).max() < 0.1 and np.abs(errs).max() < 0.4, errs
    assert np.abs(derr).max() < 0.004, derr


def test_mask_agrees_with_projected_p_ref(gen):
    """Dense-cloud points (P_ref at the stored q, stored jittered camera) that a strict depth
    test calls visible land on pixels of their own link: > 80 % exactly, > 85 % of each link's
    within one pixel (links are 2-6 px wide at 128x128)."""
    from offline.sim.render import LINKS, mask_value, point_visibility
    from offline.sim.robot_mesh import kr6

    desc, _tool, cloud = kr6("gripper")
    model = desc.model
    names = np.array(model.links)[cloud.labels]
    own = np.array([mask_value(n) for n in names])
    for index in range(4):
        item = gen.make(index, return_depth=True)
        q = item["q"]
        m = item["mask"]
        cam = CameraModel(m.shape[1], m.shape[0], item["K"], np.zeros(0), item["T_base_camera"])
        P = model.pose_points(q, cloud.P_initial, cloud.labels)
        rel = model.link_frames(q) @ np.linalg.inv(model.home_frames)
        N = np.einsum("mij,mj->mi", rel[cloud.labels][:, :3, :3], cloud.normals)
        _, vis = point_visibility(P, N, cam, item["depth"], tol=0.006, min_cos=0.7, slope_px=0.5)
        uv = cam.project(P).uv
        u = np.clip(np.rint(uv[:, 0]).astype(int), 0, cam.width - 1)
        v = np.clip(np.rint(uv[:, 1]).astype(int), 0, cam.height - 1)
        assert np.mean(m[v[vis], u[vis]] == own[vis]) > 0.8
        pad = np.pad(m, 1, mode="edge")
        near = np.stack([pad[v + 1 + dv, u + 1 + du] for dv in (-1, 0, 1) for du in (-1, 0, 1)], 1)
        hit = (near == own[:, None]).any(1)
        for ln in LINKS:
            sel = vis & (names == ln)
            if sel.sum() >= 20:
                assert hit[sel].mean() > 0.85, (index, ln, hit[sel].mean())


def test_occluder_hides_a_link_and_free_links_stay_visible(gen):
    """A sphere placed on the camera ray to the tool hides link_6 (+ tool): visibility ~0,
    while the unoccluded forearm (link_4) stays ~1 and the base is unchanged."""
    from offline.sim.render import LINKS, Distractor, default_scene, link_visibility

    r, cam, samples = gen.renderer, gen.setup.render_camera, gen.samples
    q = np.radians([45, -90, 90, 0, 0, 0])
    T = gen.model.link_frames(q)
    f0 = r.render(q, cam, default_scene())
    free = link_visibility(samples, T, cam, f0.depth, f0.mask)
    i4, i6, ib = LINKS.index("link_4"), LINKS.index("link_6"), LINKS.index("base_link")
    assert free[i4] > 0.9 and free[i6] > 0.9, free
    sel = samples.link == i6
    Ts = T[samples.frame_index[sel]]
    P6 = np.einsum("sij,sj->si", Ts[:, :3, :3], samples.points[sel]) + Ts[:, :3, 3]
    centre = 0.5 * (P6.min(0) + P6.max(0))
    eye = cam.T_base_camera[:3, 3]
    sc = default_scene()
    sc.distractors = [Distractor("sphere", (0.09,), eye + 0.8 * (centre - eye), occluder=True)]
    f = r.render(q, cam, sc)
    occ = link_visibility(samples, T, cam, f.depth, f.mask)
    assert occ[i6] < 0.1, occ
    assert occ[i4] > 0.9, occ
    assert occ[ib] == pytest.approx(free[ib], abs=0.02)
    # leaving the image counts too: shift the principal point so the arm's end is outside
    out = CameraModel(cam.width, cam.height, cam.K + np.array([[0, 0, -60.0], [0, 0, 0], [0, 0, 0]]), cam.D,
                      cam.T_base_camera)
    f2 = r.render(q, out, default_scene())
    border = link_visibility(samples, T, out, f2.depth, f2.mask)
    assert border[i6] < 0.1 and border[ib] > 0.5, border


def test_same_seed_same_images(gen, setup):
    from offline.sim.datagen import SampleGenerator

    a = gen.make(11)
    gen.make(12)  # renderer state from other images must not leak
    b = gen.make(11)
    for k in ("image", "mask", "q", "visibility", "K", "T_base_camera"):
        np.testing.assert_array_equal(a[k], b[k])
    other = SampleGenerator(setup, seed=7)  # a fresh process-like generator
    try:
        c = other.make(11)
    finally:
        other.close()
    np.testing.assert_array_equal(a["image"], c["image"])
    np.testing.assert_array_equal(a["mask"], c["mask"])
    d = gen.make(13)
    assert not np.array_equal(a["image"], d["image"]) and not np.allclose(a["q"], d["q"])


def test_calibration_jitter_within_bounds(gen, setup):
    jit = setup.cfg.camera_jitter
    nominal = setup.render_camera
    s = setup.crop[2] / setup.cfg.render.width  # full-image pixels per stored pixel
    for i in range(5):
        it = gen.make(100 + i)
        dT = np.linalg.inv(nominal.T_base_camera) @ it["T_base_camera"]
        assert np.abs(it["T_base_camera"][:3, 3] - nominal.T_base_camera[:3, 3]).max() <= jit.translation + 1e-12
        angle = np.degrees(np.arccos(np.clip((np.trace(dT[:3, :3]) - 1) / 2, -1, 1)))
        assert angle <= np.sqrt(3) * jit.rotation_deg + 1e-9
        assert abs(it["K"][0, 0] / nominal.K[0, 0] - 1) <= jit.focal_rel + 1e-9
        assert np.abs(it["K"][:2, 2] - nominal.K[:2, 2]).max() * s <= jit.principal_px * (1 + jit.focal_rel) + 1e-6
