import json

import numpy as np
import pytest

from armpose_ros.camera import CameraModel
from armpose_ros.metadata import FitCalibration, InputSpec, Keypoints, ModelMetadata
from armpose_ros.paths import data_file
from armpose_ros.tool import get_tool
from armpose_ros.viewpoints import default_viewpoints


@pytest.fixture
def metadata(kr6_cloud):
    desc, tool, cloud = kr6_cloud
    idx = np.arange(0, len(cloud.P_initial), 97)
    return ModelMetadata("test", desc.model, tool, default_viewpoints(4),
                         CameraModel.from_yaml(data_file("config", "camera.yaml")),
                         InputSpec(128, 128, (100, 40, 440, 440)),
                         Keypoints(cloud.P_initial[idx], cloud.labels[idx], idx))


def test_roundtrip(metadata, tmp_path, rng):
    p = tmp_path / "m.json"
    metadata.save(p)
    m2 = ModelMetadata.load(p)
    assert m2.output_shape == metadata.output_shape == (4, len(metadata.keypoints), 3)
    q = metadata.robot.random_poses(3, rng)
    np.testing.assert_allclose(m2.robot.pose_points(q, m2.keypoints.P_initial, m2.keypoints.labels),
                               metadata.robot.pose_points(q, metadata.keypoints.P_initial, metadata.keypoints.labels),
                               atol=1e-8)
    np.testing.assert_allclose(m2.T_V, metadata.T_V)
    assert m2.tool == metadata.tool


def test_bad_metadata(metadata, tmp_path):
    d = metadata.to_dict()
    p = tmp_path / "m.json"
    d["onnx"]["output_shape"] = [4, 3, 3]
    p.write_text(json.dumps(d))
    with pytest.raises(ValueError, match="output_shape"):
        ModelMetadata.load(p)
    p.write_text(json.dumps({"format": "other"}))
    with pytest.raises(ValueError, match="not an armpose_ros model"):
        ModelMetadata.load(p)
    p.write_text("{")
    with pytest.raises(ValueError, match="not valid JSON"):
        ModelMetadata.load(p)
    with pytest.raises(FileNotFoundError):
        ModelMetadata.load(tmp_path / "none.json")


def test_calibration_roundtrip_and_checks(metadata, tmp_path):
    from dataclasses import replace

    cal = FitCalibration({"refine": (8.1, 7.9, 6.0, 5.5, 4.0, 2.5), "paper": (9.0,) * 6}, images=500, seed=3)
    md = replace(metadata, calibration=cal)
    p = tmp_path / "m.json"
    md.save(p)
    assert ModelMetadata.load(p).calibration == cal
    assert ModelMetadata.load(p).keypoints.P_initial.shape == metadata.keypoints.P_initial.shape
    assert "calibration" not in metadata.to_dict()  # optional: a model without one loads as before
    for bad, msg in (({"sigma_scale": {"refine": [1.0] * 5}, "images": 1, "seed": 0}, "must be 6 positive"),
                     ({"sigma_scale": {"refine": [1.0] * 5 + [0.0]}, "images": 1, "seed": 0}, "must be 6 positive"),
                     ({"sigma_scale": [1.0] * 6, "images": 1, "seed": 0}, "calibration unreadable"),
                     ({"images": 1, "seed": 0}, "calibration unreadable")):
        d = md.to_dict()
        d["calibration"] = bad
        p.write_text(json.dumps(d))
        with pytest.raises(ValueError, match=msg):
            ModelMetadata.load(p)


def test_unknown_tool():
    with pytest.raises(ValueError, match="unknown tool"):
        get_tool("hammer")
