import numpy as np
import pytest

from armpose_ros.camera import CameraModel
from armpose_ros.paths import data_file
from armpose_ros.viewpoints import Viewpoint, default_viewpoints, from_viewpoints, stack_T_V, to_viewpoints


@pytest.fixture(scope="module")
def cam():
    return CameraModel.from_yaml(data_file("config", "camera.yaml"))


def test_viewpoint_roundtrip(rng):
    T_V = stack_T_V(default_viewpoints(4))
    P = rng.normal(size=(7, 50, 3))
    views = to_viewpoints(P, T_V)
    assert views.shape == (7, 4, 50, 3)
    back = from_viewpoints(views, T_V)
    assert np.abs(back - P[:, None]).max() < 1e-12


def test_viewpoints_differ_and_look_at_centre():
    vps = default_viewpoints(4, polar_deg=60, radius=2.0)
    T_V = stack_T_V(vps)
    centre = to_viewpoints(np.zeros((1, 3)), T_V)[:, 0]
    np.testing.assert_allclose(centre, [[0, 0, 2.0]] * 4, atol=1e-12)  # on the optical axis, 2 m ahead
    assert len({tuple(np.round(T[:3, 3], 6)) for T in np.linalg.inv(T_V)}) == 4
    with pytest.raises(ValueError):
        Viewpoint(0.0, 0.0, 2.0)


def test_default_camera(cam, kr6_cloud):
    desc, _tool, cloud = kr6_cloud
    assert (cam.width, cam.height) == (640, 480)
    assert 2.3 < np.linalg.norm(cam.T_base_camera[:3, 3]) < 2.7
    pr = cam.project(cloud.P_initial)
    assert pr.in_image.all()


def test_point_behind_camera_is_reported(cam):
    behind = cam.T_base_camera[:3, 3] - cam.T_base_camera[:3, 2]  # 1 m behind the lens
    pr = cam.project(np.stack([behind, np.zeros(3)]))
    assert not pr.in_front[0] and not pr.in_image[0] and np.isnan(pr.uv[0]).all()
    assert pr.in_front[1] and pr.in_image[1]


def test_projection_matches_opencv(rng):
    cv2 = pytest.importorskip("cv2")
    K = np.array([[510.0, 0.0, 330.0], [0.0, 505.0, 236.0], [0, 0, 1]])
    D = np.array([-0.12, 0.05, 0.001, -0.002, 0.01])
    from armpose_ros.camera import look_at
    cam = CameraModel(640, 480, K, D, look_at([2, 1, 1], [0, 0, 0.4]))
    P = rng.uniform(-0.5, 0.5, size=(200, 3)) + [0, 0, 0.4]
    T = cam.T_camera_base
    rvec, _ = cv2.Rodrigues(T[:3, :3])
    ref, _ = cv2.projectPoints(P, rvec, T[:3, 3], K, D)
    np.testing.assert_allclose(cam.project(P).uv, ref[:, 0], atol=1e-6)


def test_camera_yaml_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.yaml"):
        CameraModel.from_yaml(tmp_path / "missing.yaml")
    bad = tmp_path / "bad.yaml"
    bad.write_text("image_width: 640\nimage_height: 480\n")
    with pytest.raises(ValueError, match="camera_matrix"):
        CameraModel.from_yaml(bad)
    noext = tmp_path / "noext.yaml"
    noext.write_text(data_file("config", "camera.yaml").read_text().split("extrinsics:")[0])
    with pytest.raises(ValueError, match="extrinsics"):
        CameraModel.from_yaml(noext)
    ext = tmp_path / "ext.yaml"
    ext.write_text("extrinsics:\n  translation: [2.5, 0, 0.5]\n  rotation_xyzw: [0.5, -0.5, 0.5, -0.5]\n")
    cam = CameraModel.from_yaml(noext, extrinsics_path=ext)
    np.testing.assert_allclose(cam.T_base_camera[:3, 3], [2.5, 0, 0.5])


def test_camera_dict_roundtrip(cam):
    c2 = CameraModel.from_dict(cam.to_dict())
    np.testing.assert_allclose(c2.T_base_camera, cam.T_base_camera)
    np.testing.assert_allclose(c2.K, cam.K)
