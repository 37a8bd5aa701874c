"""The fovea's second stage end to end on a tiny rendered fovea dataset: targets, training, export, runtime."""
import csv
import json

import numpy as np
import pytest
import torch

from armpose_ros.camera import CameraModel
from armpose_ros.fovea import FoveaView
from armpose_ros.paths import data_file


@pytest.fixture(scope="module")
def fovea_data(tmp_path_factory):
    from offline.sim.datagen import generate

    out = tmp_path_factory.mktemp("tiny_fovea")
    generate(out, 64, seed=4, workers=1, progress=False,
             overrides={"render": {"width": 64, "height": 64}, "fovea": {"enabled": True, "size": 64}})
    return out


def test_fovea_targets_are_the_keypoints_in_the_fovea(fovea_data):
    from offline.learn.train_fovea import fovea_points, fovea_targets, prepare_data
    from offline.sim.dataset import SyntheticDataset

    images, tgt, R, z0, spec, sel = prepare_data(fovea_data)
    ds = SyntheticDataset(fovea_data)
    assert ds.is_fovea and images.shape == (64, 64, 64, 3) and tgt.shape == (64, len(sel), 3)
    info = ds.manifest
    _spec, model, sel2, P0, lab = fovea_points(info, None)
    assert np.array_equal(sel, sel2) and set(model.links[i] for i in lab) == {"link_5", "link_6"}
    cam = CameraModel.from_dict(info["camera"])
    q = ds.labels()["q"]
    for i in range(3):  # through FoveaView: the same pixels and depth offsets
        K = np.array([[spec.size / 2 * z0[i] / spec.half_width_m, 0, (spec.size - 1) / 2],
                      [0, spec.size / 2 * z0[i] / spec.half_width_m, (spec.size - 1) / 2], [0, 0, 1]])
        v = FoveaView(R[i].astype(float), float(z0[i]), K)
        uv, dz = v.project(cam.to_camera(model.pose_points(q[i], P0, lab)))
        # depth relative to the keypoints' centroid (the run time's anchor)
        assert np.allclose(tgt[i, :, :2], uv, atol=1e-3) and np.allclose(tgt[i, :, 2], dz - dz.mean(), atol=1e-5)
    # the wrist is in the fovea: most keypoints inside it, near its centre on average
    inside = ((tgt[..., :2] > 0) & (tgt[..., :2] < spec.size - 1)).all(-1)
    assert inside.mean() > 0.9
    assert np.abs(np.median(tgt[..., :2], axis=(0, 1)) - (spec.size - 1) / 2).max() < spec.size / 6
    assert fovea_targets(model, P0, lab, q[:2], R[:2], z0[:2], cam, spec).shape == (2, len(sel), 3)


def test_fovea_training_learns_exports_and_runs_in_the_runtime(fovea_data, tmp_path):
    from armpose_ros.inference import PerspectiveGeneratorRuntime
    from armpose_ros.metadata import InputSpec, ModelMetadata
    from armpose_ros.preprocess import crop_camera, workspace_crop
    from armpose_ros.viewpoints import default_viewpoints, stack_T_V
    from offline.learn.export import build_metadata, export_fovea, export_onnx
    from offline.learn.network import LiftGeometry, NetConfig, build_network
    from offline.learn.train import TrainConfig
    from offline.learn.train_fovea import prepare_data, train
    from offline.sim.robot_mesh import kr6

    images, tgt, R, z0, spec, sel = prepare_data(fovea_data)
    net_cfg = NetConfig(input_size=64, n_views=1, n_points=len(sel), widths=(8, 16, 16, 32), blocks=(1, 1, 1, 1),
                        decoder_channels=16)
    cfg = TrainConfig(epochs=3, batch=16, lr=3e-3, val_fraction=0.25)
    net = train(images, tgt, R, z0, spec, net_cfg, cfg, tmp_path, log=lambda *a: None)
    rows = list(csv.DictReader((tmp_path / "log.csv").open()))
    assert len(rows) == 3 and float(rows[-1]["train_loss"]) < float(rows[0]["train_loss"])
    assert (tmp_path / "best.pt").is_file() and (tmp_path / "curves.png").stat().st_size > 1000
    # a warm restart (--init) starts a new run at the checkpoint's validation error, not from scratch
    best = min(float(r["val_error_mm"]) for r in rows)
    warm_cfg = TrainConfig(epochs=1, batch=16, lr=1e-9, val_fraction=0.25)
    train(images, tgt, R, z0, spec, net_cfg, warm_cfg, tmp_path / "warm", log=lambda *a: None,
          init=tmp_path / "best.pt")
    train(images, tgt, R, z0, spec, net_cfg, warm_cfg, tmp_path / "cold", log=lambda *a: None)
    warm, cold = (float(next(csv.DictReader((tmp_path / d / "log.csv").open()))["val_error_mm"])
                  for d in ("warm", "cold"))
    assert abs(warm - best) < 0.01 * best and abs(warm - best) < 0.1 * abs(cold - best), (warm, best, cold)

    # a stage-1 model (random weights) with the default keypoints, then the fovea beside it
    desc, tool, cloud = kr6("gripper")
    kp = json.loads(data_file("models", "keypoints_gripper.json").read_text())
    idx = np.asarray(kp["source_index"])
    cam = CameraModel.from_dict(json.loads((fovea_data / "manifest.json").read_text())["camera"])
    cam_in = crop_camera(cam, workspace_crop(cam), (64, 64))
    geo = LiftGeometry(cam_in.K, cam_in.T_base_camera, stack_T_V(default_viewpoints(4)), np.full(len(idx), 2.4))
    main = build_network(NetConfig(input_size=64, n_points=len(idx), widths=(8, 16, 16, 32), blocks=(1, 1, 1, 1),
                                   decoder_channels=8), geo)
    md = build_metadata("tiny", desc, tool, default_viewpoints(4), cam, InputSpec(64, 64, workspace_crop(cam)),
                        cloud.P_initial[idx], cloud.labels[idx], idx)
    out = tmp_path / "model"
    path = export_onnx(main, md, out)
    for p in net.parameters():  # non-uniform soft-argmaxes, so the comparison means something
        torch.nn.init.normal_(p, std=0.3)
    net.eval()
    export_fovea(net, md, spec, sel, out)
    rt = PerspectiveGeneratorRuntime(path, threads=1)
    assert rt.fovea is not None and rt.metadata.fovea.keypoint_index == tuple(sel.tolist())
    x = np.random.default_rng(0).normal(size=(4, 3, 64, 64)).astype(np.float32)
    with torch.no_grad():
        ref = net(torch.from_numpy(x)).numpy()
    got = rt.fovea.session.run(None, {rt.fovea.input_name: x})[0]
    assert np.abs(got[..., :2] - ref[..., :2]).max() < 1e-3 and np.abs(got[..., 2] - ref[..., 2]).max() < 1e-4

    # the runtime replaces exactly the fovea's keypoints, with points near the anchor
    img = np.random.default_rng(1).integers(0, 255, (480, 640, 3), dtype=np.uint8)
    P0 = desc.model.pose_points(np.zeros(6), cloud.P_initial[idx], cloud.labels[idx])
    P1, views = rt.fovea.refine([img], P0[None])
    other = np.setdiff1d(np.arange(len(idx)), sel)
    assert np.array_equal(P1[0, other], P0[other]) and not np.allclose(P1[0, sel], P0[sel])
    anchor = cam.T_base_camera[:3, :3] @ (views[0].R[:, 2] * views[0].z0) + cam.T_base_camera[:3, 3]
    assert np.allclose(anchor, P0[sel].mean(0), atol=1e-9)
    assert np.linalg.norm(P1[0, sel] - anchor, axis=1).max() < 3 * spec.half_width_m
    # metadata round trip, and a fovea for the wrong keypoints is refused
    md2 = ModelMetadata.load(path.with_suffix(".json"))
    assert md2.fovea == rt.metadata.fovea
    d = json.loads(path.with_suffix(".json").read_text())
    d["fovea"]["keypoint_index"] = [int(other[0])] + d["fovea"]["keypoint_index"][1:]
    with pytest.raises(ValueError, match="fovea keypoints lie on links"):
        ModelMetadata.from_dict(d)
    # the evaluation runs the fovea on its fresh renders and reports the twin-resolved errors
    from offline.evaluation.evaluate import evaluate

    r = evaluate(path, tmp_path / "eval", n_random=4, sweep_step=120.0, quick=True, progress=False)
    assert r["timing_ms"]["fovea"]["p50"] > 0
    m = r["modes"]["refine"]
    tw, plain = np.array(m["random_mae_twin_resolved_deg"]), np.array(m["random_mae_deg"])
    assert np.allclose(tw[:3], plain[:3])  # the twin changes the wrist only
    from offline.evaluation.evaluate import angle_errors, twin_resolved_errors

    raw = np.load(tmp_path / "eval" / "evaluation_raw.npz")
    e_tw = twin_resolved_errors(md.robot, raw["rand_q_refine"], raw["rand_q_true"])
    e = angle_errors(raw["rand_q_refine"], raw["rand_q_true"])
    assert np.allclose(e_tw.mean(0), tw) and np.all(e_tw[:, 3:].max(1) <= e[:, 3:].max(1) + 1e-9)
    assert np.allclose(np.median(e, 0), m["random_median_deg"])
    conf = raw["rand_confidence_refine"] >= 0.5
    for j in range(6):
        if conf[:, j].any():
            p95 = np.percentile(e_tw[conf[:, j], j], 95)
            assert np.isclose(m["random_p95_twin_resolved_confident_deg"][j], p95)
    from offline.evaluation.evaluate import monitor_errors, suggest_thresholds

    th = r["suggested_thresholds"]  # from the errors the monitor would see, by the evaluation's own rule
    e_mon = monitor_errors(md.robot, raw["rand_q_refine"], raw["rand_q_true"])
    # the twin nearest the truth by the summed discrepancy: never farther, in that sum, than the wrist-resolved one
    assert np.all(e_mon.sum(1) <= e_tw.sum(1) + 1e-6)
    again = suggest_thresholds(e_mon, raw["rand_confidence_refine"])
    assert th["warn_threshold_deg"] == again["warn_threshold_deg"]
    assert th["error_threshold_deg"] == again["error_threshold_deg"]
    assert "wrist twin resolved" in (tmp_path / "eval" / "evaluation.md").read_text()
    # the node's loader says what is wrong when the fovea's file is missing
    from armpose_ros.estimator import Estimator, ModelError

    (out / md.fovea.file).unlink()
    with pytest.raises(ModelError, match="fovea model file not found"):
        Estimator.load(path)


def test_suggested_thresholds_are_exceeded_by_few_of_the_frames_able_to_check_them():
    from armpose_ros.monitor import MonitorConfig
    from offline.evaluation.evaluate import suggest_thresholds

    rng = np.random.default_rng(0)
    n = 4000
    e = np.abs(rng.normal(0.0, 2.0, size=(n, 6)))  # deg: a calibrated estimator with sigma 2 deg ...
    conf = np.full((n, 6), 0.683)  # ... whose confidence P(|error| < 2 deg) says so
    e[:, 1] *= 3.0  # joint 2 errs three times more than its confidence claims
    conf[:, 2] = 0.01  # joint 3: too vague to check anything (sigma ~ 250 deg)
    conf[: n // 2, 3] = 0.999  # joint 4: half the frames are very sure (and right)
    e[: n // 2, 3] = np.abs(rng.normal(0.0, 0.6, size=n // 2))
    th = suggest_thresholds(e, conf)
    w, er = th["warn_threshold_deg"], th["error_threshold_deg"]
    assert w[0] == 6.0 and er[0] == 7.0  # checkable from 2.58 sigma (5.2 deg) on, where < 1 % are above
    assert w[1] > w[0] and er[1] > er[0]  # underclaimed errors need wider thresholds
    assert w[2] == 90.0 and er[2] == 180.0  # never checkable: no useful check
    assert w[3] == 3.0  # the floor: the sure frames (sigma 0.6 deg) alone can check 3 deg, and none exceed it
    cfg = MonitorConfig(tuple("abcdef"), (1.0,) * 6, (2.0,) * 6)
    for j in (0, 1, 3, 4, 5):
        for key, thr, lim in (("warn", w[j], 0.05), ("error", er[j], 0.01)):
            chk = cfg.checkable(conf[:, j], thr)
            assert chk.sum() >= 50 and (e[chk, j] > thr).mean() <= lim
            assert th["per_joint"][j][f"{key}_exceeded_fraction"] == pytest.approx((e[chk, j] > thr).mean())


def test_view_cosines_tell_motion_across_the_image_from_motion_in_depth(kr6_model):
    """Joint 1 turns about the vertical: a camera looking straight down has its ray along that axis (|cos| 1,
    the arm swings across the image), one level with the shoulder looks across it (|cos| ~ 0, the arm swings
    in depth).  The bins count every image once per joint and their errors are those of the images in them."""
    from armpose_ros.fitting import PoseFitter
    from offline.evaluation.evaluate import VIEW_BINS, by_view_angle, view_cosines

    f = PoseFitter(kr6_model, np.zeros((6, 3)), np.full(6, kr6_model.link_index["link_6"]))
    q = np.zeros((2, 6))
    R, t = f.fk(q[0])
    above = np.eye(4)
    above[:3, 3] = t[0] + [0.0, 0.0, 3.0]
    level = np.eye(4)
    level[:3, 3] = t[0] + [3.0, 0.0, 0.0]
    assert view_cosines(f, above, q)[0, 0] == pytest.approx(1.0)
    assert view_cosines(f, level, q)[0, 0] == pytest.approx(0.0, abs=1e-9)
    c = np.array([[0.1, 0.9], [0.1, 0.5], [0.95, 0.5]])
    e = np.array([[3.0, 1.0], [4.0, 2.0], [1.0, 6.0]])
    b = by_view_angle(e, c)["bins"]
    assert len(b) == len(VIEW_BINS) and [sum(x["count"][j] for x in b) for j in range(2)] == [3, 3]
    assert b[0]["count"] == [2, 0] and b[0]["rmse_deg"][0] == pytest.approx(np.sqrt(12.5))
    assert b[0]["mae_deg"] == [3.5, None] and b[2]["mae_deg"][1] == 4.0 and b[4]["mae_deg"] == [1.0, 1.0]
