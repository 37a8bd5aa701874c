"""Export path: torch and onnxruntime agree, and the metadata matches the network's output."""
from dataclasses import replace

import numpy as np
import onnx
import pytest
import torch

from armpose_ros.camera import CameraModel
from armpose_ros.inference import PerspectiveGeneratorRuntime
from armpose_ros.metadata import InputSpec, ModelMetadata
from armpose_ros.paths import data_file
from armpose_ros.preprocess import crop_camera, workspace_crop
from armpose_ros.viewpoints import default_viewpoints, stack_T_V
from offline.learn.export import build_metadata, export_onnx
from offline.learn.graph_rewrite import REWRITES_KEY
from offline.learn.network import (
    CoordPerspectiveGenerator,
    LiftGeometry,
    NetConfig,
    PerspectiveGenerator,
    build_network,
)


@pytest.fixture(scope="module", params=["heatmap", "coord", "regression"])
def exported(tmp_path_factory, request):
    from offline.sim.robot_mesh import kr6
    desc, tool, cloud = kr6("gripper")
    idx = np.arange(0, len(cloud.P_initial), 211)
    cfg = NetConfig(input_size=64, n_points=len(idx), widths=(8, 16, 16, 32), blocks=(1, 1, 1, 1), head_channels=8)
    torch.manual_seed(0)
    mean, std = torch.randn(4, len(idx), 3), torch.rand(4, len(idx), 3) + 0.1
    cam = CameraModel.from_yaml(data_file("config", "camera.yaml"))
    if request.param != "regression":  # camera lifting and viewpoint transforms inside the graph
        cam_in = crop_camera(cam, workspace_crop(cam), (64, 64))
        geo = LiftGeometry(cam_in.K, cam_in.T_base_camera, stack_T_V(default_viewpoints(4)), np.full(len(idx), 2.4))
        net = build_network(replace(cfg, decoder_channels=8, head=request.param), geo)
        for p in net.parameters():  # away from the near-uniform start, so the soft-argmaxes are not all at the centre
            torch.nn.init.normal_(p, std=0.3)
    else:
        net = PerspectiveGenerator(cfg, mean, std)
    with torch.no_grad():  # non-trivial batch-norm statistics
        for m in net.modules():
            if isinstance(m, torch.nn.BatchNorm2d):
                m.running_mean.uniform_(-0.5, 0.5)
                m.running_var.uniform_(0.5, 2.0)
    md = build_metadata("tiny", desc, tool, default_viewpoints(4), cam, InputSpec(64, 64, workspace_crop(cam)),
                        cloud.P_initial[idx], cloud.labels[idx], idx)
    path = export_onnx(net, md, tmp_path_factory.mktemp("model"))
    return net.eval(), path


def test_torch_and_onnxruntime_agree(exported):
    net, path = exported
    rt = PerspectiveGeneratorRuntime(path, threads=1)
    x = np.random.default_rng(0).normal(size=(8, 3, 64, 64)).astype(np.float32)
    with torch.no_grad():
        ref = net(torch.from_numpy(x)).numpy()
    out = rt.run(x)
    assert out.shape == ref.shape == (8,) + rt.metadata.output_shape
    assert np.abs(out - ref).max() < 1e-4  # metres
    if isinstance(net, CoordPerspectiveGenerator):  # the export's exact graph rewrites ran (and kept the outputs)
        rewrites = {p.key: p.value for p in onnx.load(path).metadata_props}[REWRITES_KEY]
        assert "matvec" in rewrites and "fold_keypoint_maps" in rewrites


def test_metadata_matches_network(exported):
    net, path = exported
    md = ModelMetadata.load(path.with_suffix(".json"))
    assert md.output_shape == tuple(net.output_shape)
    assert md.onnx_file == path.name


def test_runtime_preprocess_and_errors(exported, tmp_path):
    _net, path = exported
    rt = PerspectiveGeneratorRuntime(path, threads=1)
    img = np.zeros((480, 640, 3), np.uint8)
    assert rt(img).shape == rt.metadata.output_shape
    with pytest.raises(ValueError, match="calibration is 640x480"):
        rt(np.zeros((240, 320, 3), np.uint8))
    with pytest.raises(FileNotFoundError):
        PerspectiveGeneratorRuntime(tmp_path / "missing.onnx")


def test_model_card_describes_each_head():
    from offline.evaluation.model_card import head_text

    assert "1/8" in head_text({"head": "heatmap", "heatmap_stride": 8})
    assert "2 bins per pixel" in head_text({"head": "coord", "heatmap_stride": 8, "coord_bins_per_px": 2})
    assert "whole-map" in head_text({})  # v0 metadata has no head field: the regression head


def test_model_card_names_the_shadow_limit_only_when_shadows_hurt():
    from offline.evaluation.model_card import _shadow_limit

    def sh(clean, shadow, seen=0.0):
        key = "random_mae_twin_resolved_deg"
        return {"trained_shadow_prob": seen, "sets": {"as configured": {key: clean + [0] * 3},
                                                      "cast shadows": {key: shadow + [0] * 3}}}

    (line,) = _shadow_limit(sh([10.0, 7.6, 12.6], [30.7, 20.6, 29.3]))
    assert "had none" in line and "10.0 / 7.6 / 12.6 to 30.7 / 20.6 / 29.3" in line
    assert "25%" in _shadow_limit(sh([10.0, 7.6, 12.6], [30.7, 20.6, 29.3], seen=0.25))[0]
    assert _shadow_limit(sh([10.0, 7.6, 12.6], [11.0, 8.0, 30.0])) == []  # joints 1-2 hold: no limit to name


def test_model_card_counts_a_partial_last_epoch_and_rounds_the_budget():
    from offline.evaluation.model_card import epochs_text, minutes

    rows = [{"epoch_s": "700"}, {"epoch_s": "720"}, {"epoch_s": "710"}, {"epoch_s": "284"}]
    assert epochs_text(rows) == "3.4 epochs"  # the last one ran 284 s of a 710 s epoch
    assert epochs_text(rows[:3]) == "3 epochs"
    assert epochs_text([{"epoch_s": "700"}]) == "1 epoch" and epochs_text([]) == "0 epochs"
    assert minutes(78.42608050902685) == "78.4" and minutes(None) == "?"
