"""The wrist fovea: geometry (pure numpy), sampling from the camera image, and its rendered training data."""
import numpy as np
import pytest

from armpose_ros.camera import CameraModel, look_at
from armpose_ros.fovea import FoveaSpec, FoveaView, fovea_rotation, outside_mask, sample_fovea


def camera(D=()):
    K = np.array([[480.0, 0, 320], [0, 480.0, 240], [0, 0, 1]])
    return CameraModel(640, 480, K, np.asarray(D, float), look_at([1.9, 1.3, 1.1], [0.15, 0.0, 0.55]))


def test_fovea_looks_at_its_anchor_upright_and_lifts_what_it_projects():
    spec = FoveaSpec(size=96, half_width_m=0.3)
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = np.array([rng.uniform(-0.8, 0.8), rng.uniform(-0.6, 0.6), rng.uniform(1.2, 3.5)])
        v = FoveaView.at(spec, a)
        R = v.R
        assert np.allclose(R.T @ R, np.eye(3), atol=1e-12) and np.linalg.det(R) > 0
        assert abs(R[0, 1]) < 1e-12 and R[0, 0] > 0  # no roll: the fovea y axis is square to the camera x axis
        uv, dz = v.project(a)
        assert np.allclose(uv, [47.5, 47.5]) and abs(dz) < 1e-12
        # +-half_width at the anchor spans the fovea
        assert np.allclose(v.project(a + R[:, 0] * 0.3)[0], [95.5, 47.5])
        X = a + rng.normal(scale=0.15, size=(50, 3))
        uv, dz = v.project(X)
        assert np.allclose(v.lift(uv, dz), X, atol=1e-12)
    # scale-normalized: 0.3 m across the ray at the anchor is half the fovea at any distance
    for d in (1.5, 3.0):
        a = np.array([0.0, 0.0, d])
        assert np.isclose(FoveaView.at(spec, a).project(a + [0.3, 0, 0])[0][0] - 47.5, 48.0)
    with pytest.raises(ValueError, match="in front of the camera"):
        FoveaView.at(spec, [0.1, 0.1, -1.0])
    with pytest.raises(ValueError):
        fovea_rotation([1.0, 0.0, 0.0])


@pytest.mark.parametrize("D", [(), (-0.2, 0.05, 0.001, -0.002, 0.0)])
def test_sample_fovea_shows_a_point_where_the_fovea_projects_it(D):
    cam = camera(D)
    spec = FoveaSpec(size=64, half_width_m=0.25)
    P = np.array([0.4, 0.1, 0.9])  # a point in the base frame
    Xc = cam.to_camera(P)
    v = FoveaView.at(spec, Xc + [0.05, -0.04, 0.1])  # anchor a little off, as the first stage's
    u_img, v_img = cam.project(P).uv
    yy, xx = np.mgrid[0:480, 0:640]
    blob = np.exp(-((xx - u_img) ** 2 + (yy - v_img) ** 2) / (2 * 2.0 ** 2))
    img = np.repeat((blob * 255).astype(np.uint8)[..., None], 3, -1)
    f = sample_fovea(img, cam, v, spec.size).astype(float)[..., 0]
    w = f / f.sum()
    centre = np.array([(w * np.arange(64)[None, :]).sum(), (w * np.arange(64)[:, None]).sum()])
    expected, _ = v.project(Xc)
    assert np.linalg.norm(centre - expected) < 0.3, (centre, expected)


def test_fovea_outside_the_image_is_zero():
    cam = camera()
    spec = FoveaSpec(size=32, half_width_m=0.4)
    # an anchor near the image's left edge: part of the fovea falls outside
    a = np.array([-0.66 * 2.0, 0.0, 2.0])
    v = FoveaView.at(spec, a)
    m = outside_mask(cam, v, spec.size)
    assert m is not None and 0.1 < m.mean() < 0.9 and m[:, 0].all() and not m[:, -1].any()
    f = sample_fovea(np.full((480, 640, 3), 200, np.uint8), cam, v, spec.size)
    assert (f[m] == 0).all() and (f[~m] > 0).all()
    assert outside_mask(cam, FoveaView.at(spec, [0.0, 0.0, 2.0]), spec.size) is None


def test_rendered_fovea_matches_the_fovea_sampled_from_the_full_image():
    """The training data's fovea (a render from the rotated, zoomed camera, with the camera jitter) is what
    the run time samples from the full 640x480 image with the calibrated camera: masks IoU > 0.95."""
    from armpose_ros.paths import data_file
    from offline.sim.datagen import SampleGenerator, prepare
    from offline.sim.randomization import load_config

    off = {"noise": {"enabled": False}, "blur": {"enabled": False}, "distractors": {"enabled": False}}
    cf = load_config(data_file("config", "datagen.yaml"),
                     {"render": {"width": 64, "height": 64, "supersample": 2},
                      "fovea": {"enabled": True, "size": 64}, **off})
    cF = load_config(data_file("config", "datagen.yaml"),
                     {"render": {"width": 640, "height": 480, "crop": "full"}, **off})
    gf, gF = SampleGenerator(prepare(cf), 5), SampleGenerator(prepare(cF), 5)
    try:
        for i in range(3):
            a, b = gf.make(i), gF.make(i)
            assert np.allclose(a["q"], b["q"])  # the same scene: the anchor's noise has its own stream
            view = FoveaView(a["fovea_R"].astype(float), float(a["fovea_z0"]), a["K"])
            m = np.repeat(((b["mask"] > 0) * 255).astype(np.uint8)[..., None], 3, -1)
            mf = sample_fovea(m, gF.setup.camera, view, 64)[..., 0] > 127
            ma = a["mask"] > 0
            assert ma.sum() > 50
            assert (ma & mf).sum() / (ma | mf).sum() > 0.95
            diff = np.abs(sample_fovea(b["image"], gF.setup.camera, view, 64).astype(int) - a["image"].astype(int))
            assert np.median(diff) <= 3
    finally:
        gf.close()
        gF.close()
