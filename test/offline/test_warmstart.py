"""The shipped ONNX model back into a trainable network: the folds undone exactly, the BatchNorms' statistics back."""
from __future__ import annotations

import copy

import numpy as np
import onnxruntime as ort
import pytest
import torch

from armpose_ros.paths import SOURCE_ROOT
from offline.learn.network import NetConfig
from offline.learn.stream import onnx_start
from offline.learn.warmstart import _module_path, net_from_onnx, restore_batch_statistics

SHIPPED = SOURCE_ROOT / "models" / "kr6r900sixx.onnx"
CAMPAIGN = SOURCE_ROOT / "models" / "campaign" / "kr6r900sixx.pt"


@pytest.mark.parametrize("node, path", [
    ("/stem/stem.0/Conv", "stem.0"),
    ("/stages.1/stages.1.0/conv1/Conv", "stages.1.0.conv1"),
    ("/stages.1/stages.1.0/skip/skip.0/Conv", "stages.1.0.skip.0"),
    ("/smooth.1/conv1/Conv", "smooth.1.conv1"),
    ("/lateral.2/lateral.2.0/Conv", "lateral.2.0"),
])
def test_an_exported_node_names_its_module(node, path):
    assert _module_path(node) == path


@pytest.fixture(scope="module")
def shipped_net():
    torch.set_num_threads(1)
    start = onnx_start(SHIPPED, CAMPAIGN)
    cfg = NetConfig.from_dict(start["cfg"])
    template = torch.load(CAMPAIGN, weights_only=False)["net"]  # the camera and viewpoints (the same as shipped)
    return net_from_onnx(SHIPPED, cfg, template=template).eval(), start


def test_the_unfolded_network_computes_what_the_shipped_model_does(shipped_net):
    net, start = shipped_net
    x = np.random.default_rng(0).random((2, 3, 128, 128), dtype=np.float32)
    sess = ort.InferenceSession(str(SHIPPED), providers=["CPUExecutionProvider"])
    want = sess.run(None, {sess.get_inputs()[0].name: x})[0]
    with torch.no_grad():
        got = net(torch.from_numpy(x)).numpy()
    assert got.shape == want.shape
    assert np.abs(got - want).max() < 1e-4  # metres: float rounding, not a different function
    assert np.abs(want).max() > 0.3  # a real cloud, not zeros
    # the run renders on from the campaign's next seed: no run trains on another's renders
    assert start["counters"]["next_seed"] == torch.load(CAMPAIGN, weights_only=False)["counters"]["next_seed"]


def test_restored_batch_statistics_keep_the_function_in_training_mode(shipped_net):
    net, _ = shipped_net
    x = torch.from_numpy(np.random.default_rng(1).random((16, 3, 128, 128), dtype=np.float32))
    with torch.no_grad():
        before = net.eval()(x)
        renormalized = copy.deepcopy(net).train()(x)  # the folded BatchNorms fed batch statistics: another function
        restore_batch_statistics(net, x)
        after_eval = net.eval()(x)
        after_train = net.train()(x)
    net.eval()
    assert (renormalized - before).norm(dim=-1).mean() > 0.01  # what the restore is for (> 1 cm per point)
    assert (after_eval - before).abs().max() < 1e-4
    assert (after_train - before).norm(dim=-1).mean() < 1e-3
