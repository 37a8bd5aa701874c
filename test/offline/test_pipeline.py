"""The documented training command end to end at toy sizes: both stages' data, training, export, and the record."""
import json

import pytest


@pytest.mark.slow
def test_pipeline_trains_exports_and_records_its_shadows(tmp_path, monkeypatch):
    from armpose_ros.estimator import Estimator
    from offline.evaluation.evaluate import trained_shadow_prob
    from offline.learn.pipeline import main

    monkeypatch.setenv("ARMPOSE_NO_REEXEC", "1")  # the command restarts itself with malloc settings otherwise
    models = tmp_path / "models"
    main(["--count", "80", "--train-minutes", "0.05", "--fovea-count", "80", "--fovea-minutes", "0.02",
          "--calib-images", "0", "--skip-eval", "--workers", "1", "--shadow-prob", "0.5", "--name", "tiny",
          "--no-compile", "--data", str(tmp_path / "data"), "--fovea-data", str(tmp_path / "fovea"),
          "--out", str(tmp_path / "run"), "--model-dir", str(models)])
    for d in ("data", "fovea"):  # both stages' renders were made with the shadows asked for
        lights = json.loads((tmp_path / d / "manifest.json").read_text())["config"]["lights"]
        assert (lights["shadow_prob"], lights["shadow_size"]) == (0.5, 256)
    est = Estimator.load(models / "tiny.onnx")  # the runtime loads both stages
    assert est.runtime.fovea is not None
    assert trained_shadow_prob(est.runtime.metadata) == 0.5  # the metadata says what the model saw


def test_fewer_images_than_a_batch_is_a_clear_error(tmp_path):
    import torch

    from offline.learn.train import Run, TrainConfig

    net = torch.nn.Linear(2, 2)
    with pytest.raises(ValueError, match="7 training images are fewer than one batch of 64"):
        Run.start(net, torch.optim.SGD(net.parameters(), lr=0.1), TrainConfig(batch=64), tmp_path, 7, False)


def test_a_total_budget_too_small_for_the_first_stage_is_a_clear_error(tmp_path, monkeypatch):
    """Without --train-minutes the first stage trains what --total-minutes leaves after the data, the fovea's
    budget and the reserve; nothing left stops the command before training, saying so."""
    from offline.learn.pipeline import main

    monkeypatch.setenv("ARMPOSE_NO_REEXEC", "1")
    with pytest.raises(SystemExit, match="leaves the first stage .* min of training"):
        main(["--count", "20", "--total-minutes", "3", "--fovea-count", "0", "--calib-images", "0", "--skip-eval",
              "--workers", "1", "--name", "tiny", "--data", str(tmp_path / "data"), "--out", str(tmp_path / "run"),
              "--model-dir", str(tmp_path / "models")])
    assert not (tmp_path / "models").exists()  # nothing trained, nothing exported


def test_a_first_stage_short_of_the_reference_run_is_warned_about():
    """The budget is wall-clock time: the default command on a slow machine says its model will be weaker."""
    from types import SimpleNamespace

    from offline.learn.pipeline import REFERENCE_FIRST_STAGE_MIN, slow_machine_note

    a = SimpleNamespace(count=150_000, total_minutes=118.0, fovea_minutes=20.0)
    assert slow_machine_note(REFERENCE_FIRST_STAGE_MIN, a) is None
    note = slow_machine_note(49.7, a)
    assert note.startswith("warning: the first stage gets 49.7 min") and "weaker model" in note
    # a run with its own sizes or budget is not measured against the reference run
    assert slow_machine_note(5.0, SimpleNamespace(count=5000, total_minutes=118.0, fovea_minutes=20.0)) is None
    assert slow_machine_note(5.0, SimpleNamespace(count=150_000, total_minutes=30.0, fovea_minutes=20.0)) is None
