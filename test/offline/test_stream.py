"""The campaign's streamed training: fresh chunks, a use cap, resume, export, and DDP on two CPU processes."""
from __future__ import annotations

import csv
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch

from armpose_ros.paths import SOURCE_ROOT

TINY = ["--chunk", "48", "--val-count", "16", "--batch", "8", "--max-uses", "1", "--pool-chunks", "2",
        "--eval-minutes", "0.02", "--hours", "1", "--threads", "1"]


def _run(args, tmp_path, timeout=300, launcher=None):
    env = {**os.environ, "ARMPOSE_NO_REEXEC": "1", "OMP_NUM_THREADS": "1"}
    cmd = (launcher or [sys.executable, "-m"]) + ["offline.learn.stream", *args]
    r = subprocess.run(cmd, cwd=SOURCE_ROOT, env=env, capture_output=True, text=True, timeout=timeout)
    assert r.returncode == 0, r.stdout[-3000:] + r.stderr[-3000:]
    return r.stdout


def _seen(state) -> int:
    return state.get("counters", {}).get("images_seen", 0)


CAMPAIGN = SOURCE_ROOT / "models" / "campaign" / "kr6r900sixx.pt"


def _log(out: Path) -> list[dict]:
    return list(csv.DictReader((out / "log.csv").open()))


def test_stream_trains_on_fresh_chunks_resumes_and_exports(tmp_path):
    out, val = tmp_path / "run", tmp_path / "val"
    _run(["--out", str(out), "--val-dir", str(val), "--max-steps", "14", *TINY], tmp_path)
    rows = _log(out)
    first = torch.load(out / "kr6r900sixx.pt", weights_only=False)
    c, c0 = first["counters"], torch.load(CAMPAIGN, weights_only=False).get("counters", {})
    assert c["images_seen"] - c0.get("images_seen", 0) == 14 * 8
    # at most --max-uses 1 an image: 112 trained images need at least 3 chunks of 48, each its own seed
    assert c["distinct_images"] - c0.get("distinct_images", 0) >= 14 * 8
    assert first["seeds"][1] - first["seeds"][0] + 1 == (c["distinct_images"] - c0.get("distinct_images", 0)) // 48
    assert c["next_seed"] > first["seeds"][1]
    assert {"rendered_per_h", "trained_per_h", "images_seen", "distinct_images", "val_error_mm"} <= set(rows[0])
    assert float(rows[-1]["trained_per_h"]) > 0 and np.isfinite(float(rows[-1]["val_error_mm"]))
    # used-up chunks are deleted: the data is never kept
    assert len(list((out / "stream").glob("chunk_*"))) <= 2 + 2  # the pool and the renders ahead of it
    # the campaign's next run starts from this one: new seeds, counters added up
    out2 = tmp_path / "run2"
    _run(["--out", str(out2), "--val-dir", str(val), "--init", str(out / "kr6r900sixx.pt"), "--max-steps", "6",
          *TINY], tmp_path)
    second = torch.load(out2 / "kr6r900sixx.pt", weights_only=False)
    assert second["seeds"][0] >= c["next_seed"]
    assert second["counters"]["images_seen"] == c["images_seen"] + 6 * 8
    assert not torch.equal(second["net"]["stem.0.weight"], first["net"]["stem.0.weight"])
    # export: the runtime's model files, the shipped model's interface
    model_dir = tmp_path / "models"
    _run(["--out", str(out2), "--export", str(model_dir)], tmp_path)
    sess = ort.InferenceSession(str(model_dir / "kr6r900sixx.onnx"))
    ref = ort.InferenceSession(str(SOURCE_ROOT / "models" / "kr6r900sixx.onnx"))
    x = np.zeros((1, 3, 128, 128), np.float32)
    run = lambda s: s.run(None, {s.get_inputs()[0].name: x})[0]  # noqa: E731
    assert run(sess).shape == run(ref).shape
    assert (model_dir / "kr6r900sixx_fovea.onnx").is_file()
    # a run from the shipped model (no checkpoint of it exists: its ONNX file, unfolded), exported with its fovea
    out3, model3 = tmp_path / "run3", tmp_path / "models3"
    _run(["--out", str(out3), "--val-dir", str(val), "--init", str(SOURCE_ROOT / "models" / "kr6r900sixx.onnx"),
          "--max-steps", "2", *TINY, "--lr", "1e-7"], tmp_path)
    assert torch.load(out3 / "kr6r900sixx.pt", weights_only=False)["seeds"][0] >= \
        torch.load(CAMPAIGN, weights_only=False)["counters"]["next_seed"]  # the campaign's seeds go on
    _run(["--out", str(out3), "--export", str(model3), "--fovea", "shipped"], tmp_path)
    from offline.learn.train import load_training_arrays, normalize, to_input

    x = normalize(to_input(torch.from_numpy(load_training_arrays(val)[0][:8]))).numpy()  # renders, not noise
    got, want = run(ort.InferenceSession(str(model3 / "kr6r900sixx.onnx"))), run(ref)
    # metres: the shipped network after two steps at lr 1e-7 (its BatchNorms' running statistics moved with the
    # batches', on 16 renders here); the campaign's network is another one
    d_shipped, d_campaign = (float(np.linalg.norm(a - want, axis=-1).mean()) for a in (got, run(sess)))
    assert d_shipped < 0.05 and d_shipped < 0.3 * d_campaign, (d_shipped, d_campaign)
    shipped_fovea = SOURCE_ROOT / "models" / "kr6r900sixx_fovea.onnx"
    assert (model3 / "kr6r900sixx_fovea.onnx").read_bytes() == shipped_fovea.read_bytes()
    assert json.loads((model3 / "kr6r900sixx.json").read_text())["fovea"]["file"] == "kr6r900sixx_fovea.onnx"


def test_the_fovea_stage_streams_its_own_renders_at_a_new_size_from_the_shipped_fovea(tmp_path):
    """--stage fovea: fovea renders (its own seed range), the shipped fovea's network unfolded from its ONNX file,
    at 64 px instead of 96 (its encoder kept, its coordinate head new), exported beside a first stage."""
    out, val = tmp_path / "fovea", tmp_path / "fval"
    log = _run(["--stage", "fovea", "--fovea-size", "64", "--out", str(out), "--val-dir", str(val),
                "--init", str(SOURCE_ROOT / "models" / "kr6r900sixx_fovea.onnx"), "--max-steps", "3", *TINY],
               tmp_path)
    assert "new (shapes changed)" in log and "mlp.0" in log and "stem.0" not in log.split("new (shapes")[1]
    state = torch.load(out / "kr6r900sixx_fovea.pt", weights_only=False)
    assert state["fovea"]["size"] == 64 and state["cfg"]["input_size"] == 64
    assert len(state["keypoint_index"]) == state["cfg"]["n_points"] == 97
    from offline.learn.stream import FOVEA_FIRST_SEED

    assert state["seeds"][0] >= FOVEA_FIRST_SEED
    assert np.isfinite(float(_log(out)[-1]["val_error_mm"]))
    model_dir = tmp_path / "models"
    _run(["--out", str(SOURCE_ROOT / "models" / "campaign"), "--export", str(model_dir), "--fovea",
          str(out / "kr6r900sixx_fovea.pt")], tmp_path)
    md = json.loads((model_dir / "kr6r900sixx.json").read_text())
    assert md["fovea"]["spec"]["size"] == 64
    # what a later --stage fovea --init of this file and the campaign's record need: the net, the data it saw
    ft = md["extra"]["training"]["fovea"]
    assert ft["net"]["input_size"] == 64 and ft["images_seen"] == state["counters"]["images_seen"] > 0
    sess = ort.InferenceSession(str(model_dir / md["fovea"]["file"]))
    assert sess.run(None, {sess.get_inputs()[0].name: np.zeros((1, 3, 64, 64), np.float32)})[0].shape == (1, 97, 3)


@pytest.mark.skipif(shutil.which("torchrun") is None and not (Path(sys.executable).parent / "torchrun").exists(),
                    reason="torchrun is not installed")
def test_ddp_two_cpu_processes_end_with_the_same_weights(tmp_path):
    torchrun = shutil.which("torchrun") or str(Path(sys.executable).parent / "torchrun")
    out, val = tmp_path / "ddp", tmp_path / "val"
    stdout = _run(["--out", str(out), "--val-dir", str(val), "--max-steps", "5", *TINY], tmp_path, timeout=400,
                  launcher=[torchrun, "--standalone", "--nproc-per-node", "2", "-m"])
    assert "all 2 ranks hold the same weights" in stdout
    state = torch.load(out / "kr6r900sixx.pt", weights_only=False)
    init = torch.load(CAMPAIGN, weights_only=False)
    assert _seen(state) - _seen(init) == 5 * 8 * 2
    assert not torch.equal(state["net"]["stem.0.weight"], init["net"]["stem.0.weight"])
