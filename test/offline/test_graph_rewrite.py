"""The exact ONNX rewrites (offline.learn.graph_rewrite): same outputs as torch, patterns found, nothing redone."""
import numpy as np
import onnx
import onnxruntime as ort
import pytest
import torch
from onnx import numpy_helper

from offline.learn import graph_rewrite
from offline.learn.graph_rewrite import REWRITES_KEY, fold_macs, optimize_file, rewrite


class _Head(torch.nn.Module):
    """The coordinate head's start as the network writes it: 1x1 maps, one row per keypoint, Linear, soft-argmax."""

    def __init__(self, C=16, m=20, c=2, side=8, hidden=32, bins=24):
        super().__init__()
        self.m = m
        self.maps = torch.nn.Conv2d(C, m * c, 1)
        self.lin = torch.nn.Linear(c * side * side, hidden)
        self.out = torch.nn.Linear(hidden, bins)
        self.register_buffer("centres", torch.arange(bins, dtype=torch.float32) * 0.5)
        self.shape = (C, side, side)

    def forward(self, x):
        h = self.lin(self.maps(x).reshape(x.shape[0], self.m, -1))
        return torch.softmax(self.out(h), -1) @ self.centres


def _export(net, path):
    torch.manual_seed(0)
    for p in net.parameters():
        torch.nn.init.normal_(p, std=0.3)
    torch.onnx.export(net.eval(), (torch.zeros(1, *net.shape),), str(path), input_names=["x"], output_names=["y"],
                      dynamic_axes={"x": {0: "batch"}, "y": {0: "batch"}}, opset_version=17, dynamo=False)
    return onnx.load(path)


def _run(model, x):
    s = ort.InferenceSession(model.SerializeToString(), providers=["CPUExecutionProvider"])
    return s.run(None, {"x": x})[0]


def _vector_matmuls(model):
    inits = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}
    return [n.name for n in model.graph.node if n.op_type == "MatMul" and n.input[1] in inits
            and inits[n.input[1]].ndim == 1]


@pytest.mark.parametrize("side, folds", [(8, True), (4, False)])
def test_rewrites_keep_the_outputs(tmp_path, side, folds):
    net = _Head(side=side)
    before = _export(net, tmp_path / "head.onnx")
    assert _vector_matmuls(before)  # the soft-argmax as torch exports it
    after, applied = rewrite(before)
    assert applied["matvec"] and not _vector_matmuls(after)
    # the fold only where it saves a quarter of the multiply-adds: 8x8 maps save 30 %, 4x4 maps would cost more
    macs = fold_macs(20, 2, 16, side * side, 32)
    assert (macs[1] <= 0.75 * macs[0]) == folds == ("fold_keypoint_maps" in applied)
    assert any(n.op_type == "Conv" for n in after.graph.node) != folds
    for batch in (1, 5):  # the batch stays dynamic
        x = np.random.default_rng(batch).normal(size=(batch, *net.shape)).astype(np.float32)
        with torch.no_grad():
            ref = net(torch.from_numpy(x)).numpy()
        assert np.abs(_run(before, x) - ref).max() < 1e-5
        assert np.abs(_run(after, x) - ref).max() < 1e-5
    record = {p.key: p.value for p in after.metadata_props}[REWRITES_KEY]
    assert record.startswith("matvec: ") and ("fold_keypoint_maps: " in record) == folds
    again, applied_again = rewrite(after)  # nothing left to do
    assert applied_again == {} and again == after


def test_a_graph_without_the_patterns_is_left_alone(tmp_path):
    net = torch.nn.Sequential(torch.nn.Conv2d(3, 4, 3), torch.nn.ReLU())
    net.shape = (3, 8, 8)
    model = _export(net, tmp_path / "plain.onnx")
    assert rewrite(model) == (model, {})
    assert optimize_file(tmp_path / "plain.onnx") == {}


def test_a_rewrite_that_changes_the_outputs_is_refused(tmp_path, monkeypatch):
    path = tmp_path / "head.onnx"
    _export(_Head(), path)
    original = path.read_bytes()

    def wrong(gr):  # "rewrites" the bin centres into other values
        name = next(n.input[1] for n in gr.g.node if n.op_type == "MatMul" and gr.inits[n.input[1]].ndim == 1)
        t = next(t for t in gr.g.initializer if t.name == name)
        t.CopyFrom(numpy_helper.from_array(gr.inits[name] + 1.0, name))
        return [name]

    monkeypatch.setattr(graph_rewrite, "REWRITES", {"wrong": wrong})
    with pytest.raises(ValueError, match="differs from the original by .* the file is left as it was"):
        optimize_file(path)
    assert path.read_bytes() == original
