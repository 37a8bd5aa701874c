"""Training loop on a tiny rendered dataset: loss goes down, checkpoints, log, curves, resume."""
import csv

import numpy as np
import pytest


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    from offline.sim.datagen import generate

    out = tmp_path_factory.mktemp("tiny_ds")
    generate(out, 96, seed=3, workers=1, progress=False, overrides={"render": {"width": 64, "height": 64}})
    return out


def _small_coord_setup(tiny_data, n_points: int = 20):
    """The tiny dataset with a small coord-head network: images, q, targets, its config, geometry and pixels."""
    from offline.learn.network import NetConfig
    from offline.learn.train import (
        compute_targets,
        image_targets,
        lift_geometry,
        load_labels,
        load_training_arrays,
        setup_targets,
    )

    images, q, info = load_training_arrays(tiny_data)
    _cfg, model, T_V, P_initial, labels = setup_targets(info, None)
    targets = compute_targets(model, T_V, P_initial[:n_points], labels[:n_points], q)
    net_cfg = NetConfig(input_size=64, n_points=n_points, widths=(8, 16, 16, 32), blocks=(1, 1, 1, 1),
                        head_channels=8, head="coord", decoder_channels=16)
    lab = load_labels(tiny_data)
    return (images, q, model, targets, net_cfg, lift_geometry(info, T_V, targets),
            image_targets(targets, T_V, lab["K"], lab["T_base_camera"]))


@pytest.mark.parametrize("head", ["heatmap", "coord", "regression"])
def test_train_reduces_error_and_resumes(tiny_data, tmp_path, head):
    from offline.learn.network import NetConfig
    from offline.learn.train import (
        TrainConfig,
        compute_targets,
        evaluate,
        image_targets,
        lift_geometry,
        load_labels,
        load_training_arrays,
        setup_targets,
        to_input,
        train,
    )

    images, q, info = load_training_arrays(tiny_data)
    assert images.shape == (96, 64, 64, 3) and q.shape == (96, 6)
    _cfg, model, T_V, P_initial, labels = setup_targets(info, None)
    targets = compute_targets(model, T_V, P_initial[:40], labels[:40], q)
    assert targets.shape == (96, 4, 40, 3)
    net_cfg = NetConfig(input_size=64, n_points=40, widths=(8, 16, 16, 32), blocks=(1, 1, 1, 1), head_channels=8,
                        head=head, decoder_channels=16)
    geometry = lift_geometry(info, T_V, targets)
    assert geometry.z_mean.shape == (40,) and np.all((geometry.z_mean > 1.0) & (geometry.z_mean < 4.0))
    cfg = TrainConfig(epochs=3, batch=16, lr=3e-3, val_fraction=0.2)
    lab = load_labels(tiny_data)
    uv = image_targets(targets, T_V, lab["K"], lab["T_base_camera"])
    net = train(images, targets, net_cfg, cfg, tmp_path, log=lambda *a: None, geometry=geometry, uv_targets=uv)
    rows = list(csv.DictReader((tmp_path / "log.csv").open()))
    assert len(rows) == 3
    # a network that predicts the mean cloud has an error of this size; training must do better than the start
    import torch
    start = float(rows[0]["val_error_mm"])
    assert float(rows[-1]["train_loss_mm"]) < float(rows[0]["train_loss_mm"])
    err = evaluate(net, torch.from_numpy(images[:16]), torch.from_numpy(targets[:16])) * 1000
    assert np.isfinite(err) and err < 5 * start
    assert (tmp_path / "best.pt").is_file() and (tmp_path / "curves.png").stat().st_size > 1000
    # resume continues from the checkpoint (one more epoch)
    cfg2 = TrainConfig(epochs=4, batch=16, lr=3e-3, val_fraction=0.2)
    train(images, targets, net_cfg, cfg2, tmp_path, resume=True, log=lambda *a: None, geometry=geometry)
    rows = list(csv.DictReader((tmp_path / "log.csv").open()))
    assert [int(r["epoch"]) for r in rows] == [1, 2, 3, 4]
    assert to_input(torch.from_numpy(images[:2])).shape == (2, 3, 64, 64)
    # a warm restart from the best weights: a new run that starts where they are, not from scratch
    best = min(float(r["val_error_mm"]) for r in rows)
    cfg3 = TrainConfig(epochs=1, batch=16, lr=1e-9, val_fraction=0.2, heatmap_weight=0.0)
    train(images, targets, net_cfg, cfg3, tmp_path / "warm", log=lambda *a: None, geometry=geometry,
          init=tmp_path / "best.pt")
    warm = float(next(csv.DictReader((tmp_path / "warm" / "log.csv").open()))["val_error_mm"])
    assert abs(warm - best) < 0.2 * best and abs(warm - best) < abs(start - best), (warm, best, start)


def test_schedule_warms_up_and_decays():
    from offline.learn.train import Schedule

    s = Schedule(1.0)
    assert s.lr(0.0) == pytest.approx(0.1) and s.lr(0.05) == pytest.approx(1.0)
    assert s.lr(0.5) < 1.0 and s.lr(1.0) == pytest.approx(0.01)


def test_hard_weight_leans_on_the_worst_images_of_a_batch():
    """hard_weight 0 is the plain smooth L1; > 0 weighs an image by its own loss, so the gradient of a badly read
    image grows relative to a well read one, and the loss of equal images does not change."""
    import torch
    import torch.nn.functional as F

    from offline.learn.train import point_loss

    y = torch.zeros(4, 2, 5, 3)
    pred = torch.full_like(y, 0.05)
    pred[0] = 0.5  # one image read much worse
    assert point_loss(pred, y) == pytest.approx(F.smooth_l1_loss(pred, y, beta=0.01).item())
    same = torch.full_like(y, 0.05)
    assert point_loss(same, y, 0.5).item() == pytest.approx(point_loss(same, y).item(), rel=1e-6)
    ratios = []
    for a in (0.0, 0.5, 1.0):
        p = pred.clone().requires_grad_(True)
        point_loss(p, y, a).backward()
        ratios.append((p.grad[0].abs().mean() / p.grad[1].abs().mean()).item())
    assert ratios[0] == pytest.approx(1.0, rel=1e-5)  # L1 region: equal gradient whatever the error
    assert ratios[0] < ratios[1] < ratios[2]
    r = (0.5 - 0.005) / (0.05 - 0.005)  # the two images' smooth L1 (beta 1 cm): 11x
    assert ratios[2] == pytest.approx(r, rel=1e-3) and ratios[1] == pytest.approx(r ** 0.5, rel=1e-3)


def test_heatmap_head_lifts_a_peak_to_its_3d_point():
    """A sharp heatmap peak at a cell centre with a depth lifts to the point the camera sees there, in each view."""
    import torch

    from armpose_ros.camera import CameraModel
    from armpose_ros.paths import data_file
    from armpose_ros.preprocess import crop_camera, workspace_crop
    from armpose_ros.viewpoints import default_viewpoints, stack_T_V, to_viewpoints
    from offline.learn.network import HeatmapPerspectiveGenerator, LiftGeometry, NetConfig

    cam = CameraModel.from_yaml(data_file("config", "camera.yaml"))
    cam_in = crop_camera(cam, workspace_crop(cam), (64, 64))
    T_V = stack_T_V(default_viewpoints(4))
    m = 5
    z_mean = np.full(m, 2.4)
    cfg = NetConfig(input_size=64, n_points=m, widths=(8, 16, 16, 32), blocks=(1, 1, 1, 1), decoder_channels=8)
    net = HeatmapPerspectiveGenerator(cfg, LiftGeometry(cam_in.K, cam_in.T_base_camera, T_V, z_mean)).eval()
    H = 64 // cfg.heatmap_stride
    rng = np.random.default_rng(1)
    rows, cols = rng.integers(0, H, m), rng.integers(0, H, m)
    depth = rng.uniform(-0.4, 0.4, m)  # depth-map value: z = z_mean + 0.5 * depth
    out = torch.zeros(1, 4 * m * 2, H, H)
    for k in range(4):
        for j in range(m):
            c = (k * m + j) * 2
            out[0, c, rows[j], cols[j]] = 50.0  # logit peak
            out[0, c + 1] = float(depth[j])
    P_views = net.lift(out.contiguous(memory_format=torch.channels_last)).detach().numpy()[0]
    s = cfg.heatmap_stride
    u, v = cols * s + (s - 1) / 2, rows * s + (s - 1) / 2
    z = z_mean + 0.5 * depth
    K = cam_in.K
    X_cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
    P_base = X_cam @ cam_in.T_base_camera[:3, :3].T + cam_in.T_base_camera[:3, 3]
    assert np.abs(P_views - to_viewpoints(P_base, T_V)).max() < 1e-4
    # and the camera projects the lifted base-frame points back onto the peaks' pixels
    assert np.abs(cam_in.project(P_base).uv - np.stack([u, v], 1)).max() < 1e-6


def test_image_targets_land_on_the_arm_and_heatmap_targets_keep_them(tiny_data):
    """Keypoint pixels through each image's jittered camera fall on the robot in its mask; the splat keeps them."""
    import torch

    from offline.learn.network import HeatmapPerspectiveGenerator, LiftGeometry, NetConfig
    from offline.learn.train import compute_targets, image_targets, load_labels, load_training_arrays, setup_targets
    from offline.sim.dataset import SyntheticDataset

    images, q, info = load_training_arrays(tiny_data)
    _cfg, model, T_V, P_initial, labels = setup_targets(info, None)
    targets = compute_targets(model, T_V, P_initial, labels, q)
    lab = load_labels(tiny_data)
    uv = image_targets(targets, T_V, lab["K"], lab["T_base_camera"])
    masks = np.concatenate([sh["masks"] for sh in SyntheticDataset(tiny_data).iter_shards(["masks"])])
    ij = np.round(uv).astype(int)
    inside = (ij[..., 0] >= 0) & (ij[..., 0] < 64) & (ij[..., 1] >= 0) & (ij[..., 1] < 64)
    n, k = np.nonzero(inside)
    on_robot = np.isin(masks[n, ij[n, k, 1], ij[n, k, 0]], np.arange(1, 8))
    assert inside.mean() > 0.95 and on_robot.mean() > 0.6  # occluded and edge keypoints miss
    cfg = NetConfig(input_size=64, n_points=uv.shape[1], widths=(8, 16, 16, 32), blocks=(1, 1, 1, 1),
                    decoder_channels=8)
    net = HeatmapPerspectiveGenerator(cfg, LiftGeometry.placeholder(4, uv.shape[1]))
    u = torch.from_numpy(uv[:8]).clamp(4, 59)  # inside the outermost cell centres (3.5 .. 59.5)
    t = net.heatmap_targets(u)
    assert torch.allclose(t.sum(1), torch.ones(8, uv.shape[1]), atol=1e-5)
    assert torch.allclose(torch.einsum("bkm,kd->bmd", t, net.grid_uv), u, atol=1e-3)


def test_coord_head_lifts_sharp_bins_to_their_3d_points():
    """Sharp column/row distributions and per-view depths lift to the points the camera sees; the splat is exact."""
    import torch

    from armpose_ros.camera import CameraModel
    from armpose_ros.paths import data_file
    from armpose_ros.preprocess import crop_camera, workspace_crop
    from armpose_ros.viewpoints import default_viewpoints, stack_T_V, to_viewpoints
    from offline.learn.network import CoordPerspectiveGenerator, LiftGeometry, NetConfig, _splat_1d

    cam = CameraModel.from_yaml(data_file("config", "camera.yaml"))
    cam_in = crop_camera(cam, workspace_crop(cam), (64, 64))
    T_V = stack_T_V(default_viewpoints(4))
    m, k = 5, 2
    z_mean = np.full(m, 2.4)
    cfg = NetConfig(input_size=64, n_points=m, widths=(8, 16, 16, 32), blocks=(1, 1, 1, 1), decoder_channels=8,
                    head="coord", coord_bins_per_px=k)
    net = CoordPerspectiveGenerator(cfg, LiftGeometry(cam_in.K, cam_in.T_base_camera, T_V, z_mean)).eval()
    rng = np.random.default_rng(2)
    bx, by = rng.integers(0, 64 * k, m), rng.integers(0, 64 * k, m)
    lx, ly = torch.zeros(1, m, 64 * k), torch.zeros(1, m, 64 * k)
    lx[0, np.arange(m), bx] = 60.0
    ly[0, np.arange(m), by] = 60.0
    depth = rng.uniform(-0.4, 0.4, (m, 4))  # per keypoint and view: z = z_mean + 0.5 * depth
    P_views = net._lift_coord(lx, ly, torch.tensor(depth[None], dtype=torch.float32)).numpy()[0]
    u, v = (bx + 0.5) / k - 0.5, (by + 0.5) / k - 0.5  # bin centres in input pixels
    K = cam_in.K
    for view in range(4):
        z = z_mean + 0.5 * depth[:, view]
        X = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], 1)
        P_base = X @ cam_in.T_base_camera[:3, :3].T + cam_in.T_base_camera[:3, 3]
        assert np.abs(P_views[view] - to_viewpoints(P_base, T_V)[view]).max() < 1e-4
    # the 1-D training targets are distributions whose expectation is the true pixel
    x = torch.tensor([[0.0, 10.3, 31.77, 63.0]])
    t = _splat_1d(x, 64 * k, k)
    assert torch.allclose(t.sum(-1), torch.ones(1, 4)) and torch.allclose(t @ net.bin_px, x, atol=1e-4)
    # and the loss is lowest at the truth
    lt = torch.log(t.clamp_min(1e-9))
    assert net.heatmap_loss((lt, lt), torch.stack([x, x], -1)) < net.heatmap_loss((lt, lt), torch.stack([x + 2, x], -1))


def test_training_precision_follows_the_cpu(monkeypatch):
    """bf16 autocast only where the CPU computes bf16 natively: emulated, it trained 9x slower than fp32."""
    import torch

    from offline.learn.train import PRECISIONS, TrainConfig, autocast, default_precision, native_bf16

    assert native_bf16("flags\t\t: fpu sse avx2 fma\n") is False  # AMD EPYC Zen 1
    assert native_bf16("flags\t\t: fpu avx512f avx512_bf16 amx_tile amx_bf16\n") is True  # Xeon with AMX
    assert native_bf16("processor : 0\n") is False
    monkeypatch.setenv("ARMPOSE_TRAIN_PRECISION", "fp32")
    assert default_precision() == "fp32" and TrainConfig().precision == "fp32"
    monkeypatch.setenv("ARMPOSE_TRAIN_PRECISION", "bf16")
    assert TrainConfig().precision == "bf16"
    x = torch.ones(2, 2)
    with autocast("bf16"):
        assert (x @ x).dtype == torch.bfloat16
    with autocast("fp32"):
        assert (x @ x).dtype == torch.float32
    monkeypatch.setenv("ARMPOSE_TRAIN_PRECISION", "fp16")
    with pytest.raises(ValueError, match="ARMPOSE_TRAIN_PRECISION"):
        default_precision()
    with pytest.raises(ValueError, match="precision"):
        autocast("fp16")
    assert set(PRECISIONS) == {"bf16", "fp32"}


def test_compiled_step_matches_eager_and_trains(tiny_data, tmp_path):
    """torch.compile'd forward gives the eager network's clouds and logits, and a compiled training run keeps the
    plain module's weights (the checkpoint loads into an uncompiled network)."""
    import torch

    from offline.learn.network import build_network
    from offline.learn.train import TrainConfig, compiled, normalize, to_input, train

    images, _q, _model, targets, net_cfg, geometry, uv = _small_coord_setup(tiny_data)
    cfg = TrainConfig(epochs=1, batch=16, lr=3e-3, val_fraction=0.2, compile=True, precision="fp32")
    net = train(images, targets, net_cfg, cfg, tmp_path, log=lambda *a: None, geometry=geometry, uv_targets=uv)
    assert next(csv.DictReader((tmp_path / "log.csv").open()))["val_error_mm"]
    plain = build_network(net_cfg, geometry, torch.zeros(4, 20, 3), torch.ones(4, 20, 3))
    plain.load_state_dict(torch.load(tmp_path / "best.pt", weights_only=False)["net"])  # no _orig_mod. prefix
    x = normalize(to_input(torch.from_numpy(images[:4])))
    with torch.no_grad():
        pred_e, (lx_e, _ly) = net.eval().forward_with_logits(x)
        pred_c, (lx_c, _ly) = compiled(net.forward_with_logits, True)(x)
    torch.testing.assert_close(pred_c, pred_e, atol=1e-4, rtol=1e-4)
    torch.testing.assert_close(lx_c, lx_e, atol=1e-4, rtol=1e-4)


def test_compiled_falls_back_to_eager_and_says_why(monkeypatch):
    import shutil

    from offline.learn.train import compiled

    fn = lambda x: x  # noqa: E731
    said = []
    assert compiled(fn, False, said.append) is fn and said == []
    monkeypatch.setenv("ARMPOSE_TRAIN_COMPILE", "0")
    assert compiled(fn, True, said.append) is fn and "ARMPOSE_TRAIN_COMPILE=0" in said[-1]
    monkeypatch.delenv("ARMPOSE_TRAIN_COMPILE")
    monkeypatch.delenv("CXX", raising=False)
    monkeypatch.setattr(shutil, "which", lambda name: None)
    assert compiled(fn, True, said.append) is fn and "no C++ compiler" in said[-1]


def test_twin_head_learns_the_shoulder_side_and_warm_starts_from_a_plain_checkpoint(tiny_data, tmp_path):
    """The twin head (NetConfig.twin_head) trains beside the clouds: its cross-entropy on the training images falls,
    the log has its validation accuracy, and a checkpoint without the head warm-starts it (a new head only)."""
    from dataclasses import replace

    import torch
    import torch.nn.functional as F

    from offline.learn.network import NetConfig, build_network, twin_side_target
    from offline.learn.train import TrainConfig, normalize, to_input, train, warm_start

    images, q, model, targets, plain_cfg, geometry, uv = _small_coord_setup(tiny_data)
    twin_cfg = replace(plain_cfg, twin_head=True, twin_hidden=16)
    import json
    assert NetConfig.from_dict(json.loads(json.dumps(twin_cfg.to_dict()))) == twin_cfg  # as a checkpoint keeps it
    with pytest.raises(ValueError, match="coord head only"):
        build_network(replace(twin_cfg, head="heatmap"), geometry)
    y = twin_side_target(torch.as_tensor(q[:, 1], dtype=torch.float32))
    assert torch.all((y > 0.5) == torch.as_tensor(q[:, 1] > -np.pi / 2))
    # the twin of a pose lands on the other side
    tw = np.array([model.shoulder_twin(qq) for qq in q[:20]], dtype=object)
    ok = [t is not None and abs(qq[1] + np.pi / 2) > 0.1 for t, qq in zip(tw, q[:20], strict=True)]
    assert any(ok)
    for t, qq, o in zip(tw, q[:20], ok, strict=True):
        if o:
            assert (t[1] > -np.pi / 2) != (qq[1] > -np.pi / 2)
    x = normalize(to_input(torch.from_numpy(images)))

    def bce(net):
        with torch.no_grad():
            return F.binary_cross_entropy(net.eval().forward_with_twin(x)[1], y).item()

    with pytest.raises(ValueError, match="joint angles"):
        train(images, targets, twin_cfg, TrainConfig(epochs=1), tmp_path / "no_q", log=lambda *a: None,
              geometry=geometry, uv_targets=uv)
    torch.manual_seed(0)
    start = bce(build_network(twin_cfg, geometry))
    cfg = TrainConfig(epochs=15, batch=16, lr=3e-3, val_fraction=0.2, precision="fp32", twin_weight=5.0)
    net = train(images, targets, twin_cfg, cfg, tmp_path / "twin", log=lambda *a: None, geometry=geometry,
                uv_targets=uv, q=q)
    assert bce(net) < 0.8 * start, (bce(net), start)
    rows = list(csv.DictReader((tmp_path / "twin" / "log.csv").open()))
    assert all(0.0 <= float(r["twin_val_acc"]) <= 1.0 for r in rows)
    # a plain network's checkpoint starts the twin network (the head is new); the reverse is refused
    train(images, targets, plain_cfg, TrainConfig(epochs=1, batch=16, val_fraction=0.2), tmp_path / "plain",
          log=lambda *a: None, geometry=geometry, uv_targets=uv)
    fresh = build_network(twin_cfg, geometry)
    warm_start(fresh, tmp_path / "plain" / "best.pt", log=lambda *a: None)
    plain_sd = torch.load(tmp_path / "plain" / "best.pt", weights_only=False)["net"]
    torch.testing.assert_close(fresh.state_dict()["out_x.weight"], plain_sd["out_x.weight"])
    with pytest.raises(RuntimeError, match="not a checkpoint of this network"):
        warm_start(build_network(plain_cfg, geometry), tmp_path / "twin" / "best.pt", log=lambda *a: None)
    with pytest.raises(ValueError, match="no twin head"):
        build_network(plain_cfg, geometry).forward_with_twin(x[:2])
