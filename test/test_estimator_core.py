"""The pure Estimator core: image -> angles, confidence, kept points, timings; model checks."""
import json
import shutil
from dataclasses import replace

import numpy as np
import pytest

from armpose_ros.camera import CameraModel
from armpose_ros.estimator import Estimate, Estimator, ModelError, camera_mismatch
from armpose_ros.paths import data_file
from armpose_ros.viewpoints import to_viewpoints


@pytest.fixture(scope="module")
def camera():
    return CameraModel.from_yaml(data_file("config", "camera.yaml"))


@pytest.fixture(scope="module")
def estimator(tiny_model, camera):
    return Estimator.load(tiny_model, threads=1, joint_names=[f"joint_a{i}" for i in range(1, 7)],
                          robot_name="kuka_kr6r900sixx", camera=camera)


def test_estimate_from_an_image_with_the_tiny_onnx_model(estimator):
    img = np.random.default_rng(0).integers(0, 256, size=(480, 640, 3), dtype=np.uint8)
    est = estimator.estimate(img, stamp=12.5)
    m = len(estimator.metadata.keypoints)
    assert isinstance(est, Estimate) and est.stamp == 12.5
    assert est.q.shape == (6,) and np.all(np.isfinite(est.q))
    assert est.confidence.shape == (6,) and np.all((est.confidence >= 0) & (est.confidence <= 1))
    assert est.kept.shape == (m,) and est.kept.dtype == bool
    assert est.points.shape == (m, 3) and est.residual.shape == (m,)
    assert set(est.timings) == {"preprocess", "onnx", "fovea", "fit"} and all(v >= 0 for v in est.timings.values())
    assert est.mode == "refine"
    assert np.all(estimator.robot.in_limits(est.q))
    assert estimator.joint_names == [f"joint_a{i}" for i in range(1, 7)] and estimator.model_name == "tiny"


def test_first_and_second_stage_give_what_estimate_gives(estimator):
    """The node's pipelined path (the two stages in two threads) must publish the same angles as one call."""
    rng = np.random.default_rng(3)
    imgs = [rng.integers(0, 256, size=(480, 640, 3), dtype=np.uint8) for _ in range(3)]
    estimator.reset()
    whole = [estimator.estimate(img, stamp=float(k)) for k, img in enumerate(imgs)]
    estimator.reset()
    firsts = [estimator.first_stage(img) for img in imgs]  # all first stages ahead, as the pipeline may run them
    staged = [estimator.second_stage(f, stamp=float(k)) for k, f in enumerate(firsts)]
    for a, b in zip(whole, staged, strict=True):
        np.testing.assert_allclose(b.q, a.q, atol=1e-9)
        np.testing.assert_allclose(b.confidence, a.confidence, atol=1e-9)
        np.testing.assert_allclose(b.points, a.points, atol=1e-9)
        assert b.stamp == a.stamp and set(b.timings) == set(a.timings)
    with pytest.raises(ValueError, match="calibration is 640x480"):
        estimator.first_stage(np.zeros((240, 320, 3), np.uint8))


def test_wrong_image_size_is_a_value_error(estimator):
    with pytest.raises(ValueError, match="calibration is 640x480"):
        estimator.estimate(np.zeros((240, 320, 3), np.uint8))


class _ExactRuntime:
    """A stand-in for the ONNX runtime that returns the exact clouds of a known pose."""

    def __init__(self, metadata, q):
        self.metadata = metadata
        self.q = q

    def preprocess(self, image):
        return image

    def run(self, x):
        md = self.metadata
        P = md.robot.pose_points(self.q, md.keypoints.P_initial, md.keypoints.labels)
        return to_viewpoints(P, md.T_V)[None]


def test_clean_clouds_give_the_true_pose_with_high_confidence(estimator):
    q = np.radians([20.0, -50.0, 40.0, 30.0, -25.0, 60.0])
    core = Estimator(_ExactRuntime(estimator.metadata, q))
    est = core.estimate(np.zeros((480, 640, 3), np.uint8))
    np.testing.assert_allclose(est.q, q, atol=1e-6)
    assert np.all(est.confidence > 0.9) and est.kept.all()
    md = estimator.metadata
    np.testing.assert_allclose(est.points, md.robot.pose_points(q, md.keypoints.P_initial, md.keypoints.labels),
                               atol=1e-9)


def test_tracking_keeps_the_wrist_twin_nearer_the_previous_estimate(estimator):
    """The wrist twin is the same image: with tracking, the estimator stays on the branch it was on."""
    q = np.radians([20.0, -50.0, 40.0, 30.0, -25.0, 60.0])
    robot = estimator.metadata.robot
    tw = robot.wrist_flip(q)
    rt = _ExactRuntime(estimator.metadata, q)
    core = Estimator(rt)
    core._q_prev = tw.copy()  # the previous frame read the twin
    est = core.estimate(np.zeros((480, 640, 3), np.uint8))
    assert np.degrees(np.abs(est.q - tw)).max() < 1e-3  # the same image, the tracked branch
    core.reset()
    est = core.estimate(np.zeros((480, 640, 3), np.uint8))
    np.testing.assert_allclose(est.q, q, atol=1e-6)  # no history: the fit's own answer


def _copy_model(tiny_model, tmp_path):
    onnx = tmp_path / "m.onnx"
    shutil.copy(tiny_model, onnx)
    shutil.copy(tiny_model.with_suffix(".json"), onnx.with_suffix(".json"))
    return onnx


def test_model_file_missing(tmp_path):
    with pytest.raises(ModelError, match="model file not found: .*kr6r900sixx.onnx"):
        Estimator.load(tmp_path / "kr6r900sixx.onnx")


def test_model_metadata_missing_or_corrupt(tiny_model, tmp_path):
    onnx = _copy_model(tiny_model, tmp_path)
    onnx.with_suffix(".json").write_text("{not json")
    with pytest.raises(ModelError, match="not valid JSON"):
        Estimator.load(onnx)
    onnx.with_suffix(".json").unlink()
    with pytest.raises(ModelError, match="metadata not found"):
        Estimator.load(onnx)


def test_the_model_calibration_reaches_the_fitter(tiny_model, tmp_path):
    onnx = _copy_model(tiny_model, tmp_path)
    assert np.all(Estimator.load(onnx).fitter.sigma_scale == 1.0)  # none shipped: the covariance as it is
    d = json.loads(onnx.with_suffix(".json").read_text())
    d["calibration"] = {"sigma_scale": {"refine": [8, 7, 6, 5, 4, 3], "paper": [2] * 6}, "images": 10, "seed": 1}
    onnx.with_suffix(".json").write_text(json.dumps(d))
    assert Estimator.load(onnx).fitter.sigma_scale.tolist() == [8, 7, 6, 5, 4, 3]
    assert Estimator.load(onnx, fit_mode="paper").fitter.sigma_scale.tolist() == [2] * 6
    d["calibration"]["sigma_scale"]["refine"] = [8, 7]
    onnx.with_suffix(".json").write_text(json.dumps(d))
    with pytest.raises(ModelError, match="sigma_scale"):
        Estimator.load(onnx)


def test_model_for_another_robot(tiny_model, tmp_path):
    onnx = _copy_model(tiny_model, tmp_path)
    with pytest.raises(ModelError, match="for another robot"):
        Estimator.load(onnx, joint_names=[f"joint_{i}" for i in range(1, 7)])
    with pytest.raises(ModelError, match="for robot 'kuka_kr6r900sixx', expected 'ur5'"):
        Estimator.load(onnx, robot_name="ur5")
    d = json.loads(onnx.with_suffix(".json").read_text())
    d["robot"]["name"] = "another_arm"
    onnx.with_suffix(".json").write_text(json.dumps(d))
    with pytest.raises(ModelError, match="another_arm"):
        Estimator.load(onnx, robot_name="kuka_kr6r900sixx")


def test_model_for_another_camera(tiny_model, camera, tmp_path):
    moved = camera.T_base_camera.copy()
    moved[0, 3] += 0.05
    with pytest.raises(ModelError, match="does not fit the configured camera: .*5.0 cm"):
        Estimator.load(tiny_model, camera=camera.with_pose(moved))
    with pytest.raises(ModelError, match="320x240"):
        Estimator.load(tiny_model, camera=replace(camera, width=320, height=240))


def test_camera_mismatch_messages(camera):
    assert camera_mismatch(camera, camera) == ""
    K = camera.K.copy()
    K[0, 0] *= 1.05
    assert "focal" in camera_mismatch(camera, replace(camera, K=K))
    K = camera.K.copy()
    K[0, 2] += 10
    assert "principal point" in camera_mismatch(camera, replace(camera, K=K))
    Rz = np.eye(4)
    c, s = np.cos(np.radians(2)), np.sin(np.radians(2))
    Rz[:2, :2] = [[c, -s], [s, c]]
    T = camera.T_base_camera.copy()
    T[:3, :3] = T[:3, :3] @ Rz[:3, :3]
    assert "rotated 2.00 deg" in camera_mismatch(camera, camera.with_pose(T))


def test_overlay_draws_skeletons_points_and_bars(estimator, camera):
    from armpose_ros.monitor import FaultMonitor, Level, MonitorConfig
    from armpose_ros.overlay import CYAN, RED, WHITE, draw_overlay

    robot = estimator.robot
    mon = FaultMonitor(MonitorConfig(tuple(robot.joint_names), (3, 3, 4, 6, 6, 12), (6, 6, 8, 12, 12, 25),
                                     persistence_s=0.0))
    q = np.radians([20.0, -60.0, 50.0, 30.0, -40.0, 10.0])
    enc = q.copy()
    enc[2] += np.radians(10.0)
    reports = mon.update(0.0, q, np.ones(6), enc)
    assert reports[2].level == Level.ERROR
    img = np.full((480, 640, 3), 90, np.uint8)
    md = estimator.metadata
    P = robot.pose_points(q, md.keypoints.P_initial, md.keypoints.labels)
    out = draw_overlay(img, robot, camera, q, enc, reports, P, np.ones(len(P), bool), status_text="test")
    assert out.shape == img.shape and out.dtype == np.uint8 and (img == 90).all()  # input untouched
    colours = {tuple(c) for c in out.reshape(-1, 3)}
    assert {CYAN, WHITE, RED} <= colours  # estimate, encoder skeleton, the ERROR bar of a3
    # without an encoder reading or reports it still draws the estimate
    out2 = draw_overlay(img, robot, camera, q)
    assert CYAN in {tuple(c) for c in out2.reshape(-1, 3)}


@pytest.mark.parametrize("shape", [(128, 128, 3), (3, 96, 96, 3)])
def test_normalize_is_the_training_formula_exactly_in_nchw(shape):
    from armpose_ros.preprocess import normalize

    img = np.random.default_rng(0).integers(0, 256, shape, dtype=np.uint8)
    mean, std = (0.485, 0.456, 0.406), (0.229, 0.224, 0.225)
    x = normalize(img, mean, std)
    ref = (img.astype(np.float32) * np.float32(1 / 255) - np.float32(mean)) / np.float32(std)
    ref = np.moveaxis(ref if ref.ndim == 4 else ref[None], -1, 1)
    assert x.dtype == np.float32 and x.flags.c_contiguous and x.shape == ref.shape
    np.testing.assert_array_equal(x, ref)
