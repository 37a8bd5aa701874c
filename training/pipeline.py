"""One command from nothing to a shipped model: data, training, export, evaluation.

    python -m training.pipeline                      # the shipped model (about 2 h on 2 cores)
    python -m training.pipeline --train-minutes 10 --count 5000 --out runs/small   # a quick try

Steps: render the training set (``training.datagen``, supersampled 2x), train the
perspective generator for a fixed wall-time budget (``training.train``), export ONNX +
metadata (``training.export``) into ``--model-dir``, and run the evaluation
(``training.evaluate``) into ``--report-dir``.  The keypoints are the committed vertex
reduction (``models/keypoints_<tool>.json``, made by ``python -m training.reduction``).
"""
from __future__ import annotations

import argparse
import json
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from armpose_ros.camera import CameraModel
from armpose_ros.metadata import InputSpec
from armpose_ros.paths import SOURCE_ROOT, data_file
from armpose_ros.viewpoints import default_viewpoints


def main(argv=None):
    from .train import reexec_with_malloc_env

    reexec_with_malloc_env("training.pipeline", argv)
    from .network import HEADS

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tool", default="gripper", choices=["gripper", "none"])
    p.add_argument("--count", type=int, default=150_000, help="training images (150k: about 16 min to render)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--data", type=Path, default=None, help="dataset folder (default: data/train_<tool>)")
    p.add_argument("--out", type=Path, default=None, help="run folder (default: runs/<name>)")
    p.add_argument("--train-minutes", type=float, default=90.0)
    p.add_argument("--name", default=None, help="model name (default: kr6r900sixx, or kr6r900sixx_<tool>)")
    p.add_argument("--model-dir", type=Path, default=SOURCE_ROOT / "models")
    p.add_argument("--report-dir", type=Path, default=None,
                   help="evaluation output (default: reports/ for the shipped model, else reports/<name>)")
    p.add_argument("--eval-random", type=int, default=6000)
    p.add_argument("--skip-eval", action="store_true")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--head", default=None, choices=HEADS,
                   help="network head (default: training.network.NetConfig.head)")
    a = p.parse_args(argv)

    from .datagen import generate
    from .export import build_metadata, export_onnx
    from .robot_mesh import kr6
    from .train import (
        TrainConfig,
        compute_targets,
        image_targets,
        lift_geometry,
        load_labels,
        load_training_arrays,
        setup_targets,
        train,
    )

    name = a.name or ("kr6r900sixx" if a.tool == "gripper" else f"kr6r900sixx_{a.tool}")
    data = a.data or SOURCE_ROOT / "data" / f"train_{a.tool}"
    run = a.out or SOURCE_ROOT / "runs" / name
    t0 = time.time()
    manifest = generate(data, a.count, seed=a.seed, workers=a.workers, resume=True,
                        overrides={"render": {"tool": a.tool, "supersample": 2}})
    t_data = time.time() - t0
    if t_data < 60 and manifest.get("generation"):  # an existing dataset was reused: report how long it took
        t_data = float(manifest["generation"]["seconds"])

    images, q, info = load_training_arrays(data)
    kp_path = SOURCE_ROOT / "models" / f"keypoints_{a.tool}.json"
    net_cfg, model, T_V, P_initial, labels = setup_targets(info, kp_path)
    if a.head:
        net_cfg = replace(net_cfg, head=a.head)
    targets = compute_targets(model, T_V, P_initial, labels, q)
    cfg = TrainConfig(seed=a.seed, time_budget_min=a.train_minutes)
    t1 = time.time()
    lab = load_labels(data)
    uv = image_targets(targets, T_V, lab["K"], lab["T_base_camera"])
    net = train(images, targets, net_cfg, cfg, run, geometry=lift_geometry(info, T_V, targets), uv_targets=uv)
    t_train = time.time() - t1
    del images, targets

    desc, tool, _cloud = kr6(a.tool)
    sel = json.loads(kp_path.read_text())
    camera = CameraModel.from_yaml(data_file("config", "camera.yaml"))
    spec = InputSpec(net_cfg.input_size, net_cfg.input_size, tuple(manifest["crop"]))
    md = build_metadata(name, desc, tool, default_viewpoints(4), camera, spec, P_initial, labels,
                        np.asarray(sel["source_index"]),
                        extra={"training": {"dataset": str(data), "images": int(len(q)), "seed": a.seed,
                                            "data_seconds": round(t_data, 1), "train_seconds": round(t_train, 1),
                                            "train_config": cfg.__dict__, "net": net_cfg.to_dict(),
                                            "parameters": sum(p.numel() for p in net.parameters()),
                                            "datagen_config": manifest["config"],
                                            "code_version": manifest.get("code_version")}})
    onnx_path = export_onnx(net, md, a.model_dir)
    import torch
    torch.save({"net": net.state_dict(), "cfg": net_cfg.to_dict()}, run / f"{name}.pt")
    print(f"exported {onnx_path} ({onnx_path.stat().st_size / 1e6:.1f} MB); data {t_data / 60:.1f} min, "
          f"training {t_train / 60:.1f} min")
    if not a.skip_eval:
        from .evaluate import evaluate, markdown

        default_report = SOURCE_ROOT / "reports" if name == "kr6r900sixx" else SOURCE_ROOT / "reports" / name
        r = evaluate(onnx_path, a.report_dir or default_report, a.eval_random,
                     torch_checkpoint=run / f"{name}.pt")
        print(markdown(r))


if __name__ == "__main__":
    main()
