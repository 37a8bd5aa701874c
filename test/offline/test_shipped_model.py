"""The shipped model: loads, agrees with its metadata, works through the runtime path, and bad files fail clearly."""
import json
import shutil

import numpy as np
import pytest

from armpose_ros.estimator import Estimator, ModelError
from armpose_ros.inference import PerspectiveGeneratorRuntime
from armpose_ros.metadata import ModelMetadata
from armpose_ros.paths import data_file

MODEL = data_file("models", "kr6r900sixx.onnx")
# these check the shipped model; they switch on when models/kr6r900sixx.onnx is committed
pytestmark = pytest.mark.skipif(not MODEL.is_file(), reason=f"no shipped model yet ({MODEL})")


def test_shipped_model_files():
    assert MODEL.is_file(), f"the shipped model is missing: {MODEL}"
    md = ModelMetadata.load(MODEL.with_suffix(".json"))
    files = [MODEL, MODEL.with_suffix(".json")] + ([MODEL.parent / md.fovea.file] if md.fovea else [])
    assert sum(f.stat().st_size for f in files) < 20e6  # the whole model, second stage included
    assert md.robot.joint_names == [f"joint_a{i}" for i in range(1, 7)]
    assert md.tool.name == "gripper" and len(md.viewpoints) == 4
    assert 0.005 <= len(md.keypoints) / 20293 <= 0.02
    assert data_file("models", "MODEL_CARD.md").is_file()
    rt = PerspectiveGeneratorRuntime(MODEL, threads=1)
    assert rt.run(np.zeros((2, 3, md.input.height, md.input.width), np.float32)).shape == (2,) + md.output_shape


def test_shipped_graphs_carry_the_exact_rewrites():
    """Both shipped graphs were rewritten (``python -m offline.learn.graph_rewrite``) and nothing is left to do."""
    import onnx

    from offline.learn.graph_rewrite import REWRITES_KEY, rewrite

    md = ModelMetadata.load(MODEL.with_suffix(".json"))
    for path, expect in ((MODEL, ("matvec", "fold_keypoint_maps")), (MODEL.parent / md.fovea.file, ("matvec",))):
        model = onnx.load(path)
        record = {p.key: p.value for p in model.metadata_props}.get(REWRITES_KEY, "")
        assert all(f"{r}: " in record for r in expect), (path.name, record)
        assert rewrite(model)[1] == {}, path.name


def test_quick_evaluation_through_the_runtime_path(tmp_path):
    """A few fresh renders (never seen in training) through crop, ONNX and fitting: joints 1-3 roughly right.

    Medians, not RMSE: a sound model's rare half turns of joint 1 would decide an RMSE over a few dozen
    images (and a 40 deg sweep has 5-9 images a joint), while a broken model, crop or normalization puts the
    typical error at tens of degrees (a uniform guess: 45 or more)."""
    from offline.evaluation.evaluate import evaluate

    r = evaluate(MODEL, tmp_path, n_random=24, sweep_step=40.0, quick=False, seed=7_777_777, progress=False)
    assert (tmp_path / "evaluation.md").is_file() and (tmp_path / "fig9_sweep.png").is_file()
    m = r["modes"]["refine"]
    assert max(m["random_median_deg"][:3]) < 15.0, m["random_median_deg"]
    assert max(m["sweep_median_deg"][:3]) < 15.0, m["sweep_median_deg"]
    # with and without the tool: the trained tool's row is the random set's first images; the other is a new set
    tl = r["tools"]
    assert tl["trained_with"] == "gripper" and set(tl["sets"]) == {"gripper", "none"}
    assert tl["sets"]["none"]["images"] == tl["sets"]["gripper"]["images"] == 24 // 3
    raw = np.load(tmp_path / "evaluation_raw.npz")
    from offline.evaluation.evaluate import angle_errors

    e = angle_errors(raw["rand_q_refine"][:8], raw["rand_q_true"][:8])
    assert np.allclose(tl["sets"]["gripper"]["random_median_deg"], np.median(e, 0))
    assert "## With and without the tool" in (tmp_path / "evaluation.md").read_text()
    sh = r["shadows"]  # the first images again with cast shadows: the same poses, another image
    assert sh["trained_shadow_prob"] == 0.0 and sh["images"] == 8
    assert np.allclose(sh["sets"]["as configured"]["random_median_deg"], np.median(e, 0))
    assert sh["sets"]["cast shadows"]["random_median_deg"] != sh["sets"]["as configured"]["random_median_deg"]
    assert "## With and without cast shadows" in (tmp_path / "evaluation.md").read_text()
    t2 = m["table_II_twins_resolved"]  # the same cells (counts), with the twins resolved and the half-turn share
    assert all(t2[k][b]["count"] == m["table_II"][k][b]["count"] for k in m["table_II"] for b in m["table_II"][k])
    assert "with the image twins resolved" in (tmp_path / "evaluation.md").read_text()
    va = r["view_angle"]["bins"]  # every random image once per joint, in one viewing-direction bin
    assert [sum(b["count"][j] for b in va) for j in range(6)] == [24] * 6
    assert "## Error by viewing direction" in (tmp_path / "evaluation.md").read_text()
    sv = r["refine_solver"]  # the same clouds through the reference solver: the default agrees with it
    assert sv["solver"] == "lm" and sv["images"] == 24
    assert max(sv["abs_diff_deg"]["p50"]) < 0.1, sv["abs_diff_deg"]
    assert np.allclose(sv["default_fit"]["rmse_deg"], m["random_rmse_deg"])
    assert "## Refinement solver" in (tmp_path / "evaluation.md").read_text()
    t = r["onnx_vs_torch"]  # the network's time beside PyTorch eager, and the machine that measured it
    assert t["onnxruntime_ms"]["p50"] > 0 and t["torch_eager_fp32_ms"]["p50"] > 0 and r["cpu"]


def test_mismatched_model_files_fail_clearly(tmp_path):
    onnx = tmp_path / "m.onnx"
    shutil.copy(MODEL, onnx)
    d = json.loads(MODEL.with_suffix(".json").read_text())
    if d.get("fovea"):  # the second stage's file travels with the model
        shutil.copy(MODEL.parent / d["fovea"]["file"], tmp_path / d["fovea"]["file"])
    # metadata for another robot
    other = json.loads(json.dumps(d))
    other["robot"]["joints"][0]["name"] = "shoulder_pan_joint"
    onnx.with_suffix(".json").write_text(json.dumps(other))
    with pytest.raises(ModelError, match="another robot"):
        Estimator.load(onnx, joint_names=[f"joint_a{i}" for i in range(1, 7)])
    # metadata declaring fewer keypoints than the network outputs
    fewer = json.loads(json.dumps(d))
    fewer["keypoints"]["P_initial"] = fewer["keypoints"]["P_initial"][:-5]
    fewer["keypoints"]["link"] = fewer["keypoints"]["link"][:-5]
    fewer["keypoints"].pop("source_index", None)
    fewer["onnx"]["output_shape"][1] -= 5
    fewer.pop("fovea", None)  # the first stage's shape is what this checks
    onnx.with_suffix(".json").write_text(json.dumps(fewer))
    with pytest.raises((ModelError, ValueError), match="output shape"):
        Estimator.load(onnx)
    # a corrupt ONNX file
    onnx.with_suffix(".json").write_text(json.dumps(d))
    onnx.write_bytes(MODEL.read_bytes()[:1000])
    with pytest.raises((ModelError, ValueError), match="cannot load ONNX model"):
        Estimator.load(onnx)


def test_overlapped_fovea_is_kept_only_while_the_wrist_stands_still():
    """overlap_fovea reads the fovea beside the first stage at the previous frame's anchor; the read is kept only
    after a frame in which the wrist stood still and when this frame's first stage agrees within the tolerance,
    and then it is what the one-after-the-other path reads (same anchor); otherwise the fovea is read again."""
    from offline.evaluation.evaluate import TestRenderer

    r = TestRenderer("gripper", 7_777_001)
    try:
        a, b = r.make(0)["image"], r.make(1)["image"]
    finally:
        r.close()
    seq = Estimator.load(MODEL, threads=1)
    ovl = Estimator.load(MODEL, threads=1, overlap_fovea=True)
    untracked = Estimator.load(MODEL, threads=1, overlap_fovea=True)
    untracked.track = False  # independent images: a previous frame says nothing about this one
    flags = []
    try:
        for img in [a, a, a, b, b, a]:
            e_seq, e_ovl = seq.estimate(img), ovl.estimate(img)
            flags.append(e_ovl.fovea_overlapped)
            np.testing.assert_allclose(e_ovl.points, e_seq.points, rtol=0, atol=1e-9)
            np.testing.assert_allclose(e_ovl.q, e_seq.q, rtol=0, atol=1e-9)
            assert not untracked.estimate(img).fovea_overlapped
        ovl.reset()  # a new sequence: nothing is read ahead until the wrist has stood still again
        assert not ovl.estimate(a).fovea_overlapped and not ovl.estimate(a).fovea_overlapped
        assert ovl.estimate(a).fovea_overlapped
    finally:
        ovl.close()
        untracked.close()
    assert flags == [False, False, True, False, False, False]
    assert ovl.estimate(a).q.shape == (6,)  # still usable after close
