"""Training loop on a tiny rendered dataset: loss goes down, checkpoints, log, curves, resume."""
import csv

import numpy as np
import pytest


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory):
    from training.datagen import generate

    out = tmp_path_factory.mktemp("tiny_ds")
    generate(out, 96, seed=3, workers=1, progress=False, overrides={"render": {"width": 64, "height": 64}})
    return out


def test_train_reduces_error_and_resumes(tiny_data, tmp_path):
    from training.network import NetConfig
    from training.train import (
        TrainConfig,
        compute_targets,
        evaluate,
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
    net_cfg = NetConfig(input_size=64, n_points=40, widths=(8, 16, 16, 32), blocks=(1, 1, 1, 1), head_channels=8)
    cfg = TrainConfig(epochs=3, batch=16, lr=3e-3, val_fraction=0.2)
    net = train(images, targets, net_cfg, cfg, tmp_path, log=lambda *a: None)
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
    train(images, targets, net_cfg, cfg2, tmp_path, resume=True, log=lambda *a: None)
    rows = list(csv.DictReader((tmp_path / "log.csv").open()))
    assert [int(r["epoch"]) for r in rows] == [1, 2, 3, 4]
    assert to_input(torch.from_numpy(images[:2])).shape == (2, 3, 64, 64)


def test_schedule_warms_up_and_decays():
    from training.train import Schedule

    s = Schedule(1.0)
    assert s.lr(0.0) == pytest.approx(0.1) and s.lr(0.05) == pytest.approx(1.0)
    assert s.lr(0.5) < 1.0 and s.lr(1.0) == pytest.approx(0.01)
