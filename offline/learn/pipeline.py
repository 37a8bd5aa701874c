"""One command from nothing to a shipped model: data, training, export, evaluation.

    python -m offline.learn.pipeline                      # the shipped model (2 h on 2 cores, by its clock)
    python -m offline.learn.pipeline --train-minutes 10 --count 5000 --fovea-count 3000 --fovea-minutes 5 \
        --out runs/small --name small                # a quick try

Steps: render the training set (``offline.sim.datagen``, supersampled 2x) and the wrist fovea's
(:mod:`armpose_ros.fovea`, ``fovea.enabled``); train the perspective generator
(``offline.learn.train``) for what is left of ``--total-minutes`` once the fovea's training budget and
a reserve for loading, exports and calibration are set aside, and export ONNX + metadata
(``offline.learn.export``) into ``--model-dir``; train the fovea's network for its own budget
(``offline.learn.train_fovea``) and export it beside the first (``<name>_fovea.onnx``, added to the
metadata); then the fit's calibration on fresh images (``offline.evaluation.calibrate``, into the
metadata).  That is the 2 hours; the evaluation (``offline.evaluation.evaluate``) into ``--report-dir``
comes after them.  Both networks train with ``torch.compile`` (``--no-compile``: eager).  The keypoints
are the committed vertex reduction (``models/keypoints_<tool>.json``, made by
``python -m offline.sim.reduction``).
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

# The first stage's training minutes in run s18 (2026-12-14, docs/performance.md): the documented command on a machine
# that rendered 230-250 img/s and trained 190-199 img/s, the run whose model is within 20 % of the shipped one
REFERENCE_FIRST_STAGE_MIN = 78.9
# the command's default sizes and budgets (its options' defaults): the reference run's
DEFAULTS = {"count": 150_000, "total_minutes": 118.0, "fovea_minutes": 20.0}


def slow_machine_note(train_minutes: float, a) -> str | None:
    """A warning when the wall-clock budget leaves the first stage much less training than the reference run had:
    the budget is time, not images, so a slower machine (or a busy one) makes a weaker model in the same 2 hours."""
    if any(getattr(a, k) != v for k, v in DEFAULTS.items()) or train_minutes >= 0.8 * REFERENCE_FIRST_STAGE_MIN:
        return None
    return (f"warning: the first stage gets {train_minutes:.1f} min, against {REFERENCE_FIRST_STAGE_MIN} min in run "
            "s18 (2026-12-14, docs/performance.md), whose model is within 20 % of the shipped one: rendering was "
            "slower on this machine, or it is busy, so expect a weaker model (see its validation error and epochs in "
            "log.csv)")


def main(argv=None):
    from offline.learn.train import reexec_with_malloc_env

    reexec_with_malloc_env("offline.learn.pipeline", argv)
    from offline.learn.network import HEADS

    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--tool", default="gripper", choices=["gripper", "none"])
    p.add_argument("--count", type=int, default=DEFAULTS["count"],
                   help="training images (150k: about 16 min to render)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--data", type=Path, default=None, help="dataset folder (default: data/train_<tool>)")
    p.add_argument("--out", type=Path, default=None, help="run folder (default: runs/<name>)")
    p.add_argument("--total-minutes", type=float, default=DEFAULTS["total_minutes"],
                   help="wall-clock budget from the start to the calibrated model; the first stage trains for what "
                        "is left after rendering both datasets, less --fovea-minutes and --reserve-minutes")
    p.add_argument("--train-minutes", type=float, default=None,
                   help="first stage's training budget (default: from --total-minutes)")
    p.add_argument("--reserve-minutes", type=float, default=3.0,
                   help="set aside for loading the fovea's data, both exports and the calibration (0.6 min in run s18)")
    p.add_argument("--no-compile", action="store_true", help="train both networks eager, without torch.compile")
    p.add_argument("--name", default=None, help="model name (default: kr6r900sixx, or kr6r900sixx_<tool>)")
    p.add_argument("--model-dir", type=Path, default=SOURCE_ROOT / "models")
    p.add_argument("--report-dir", type=Path, default=None,
                   help="evaluation output (default: reports/ for the shipped model, else reports/<name>)")
    p.add_argument("--eval-random", type=int, default=6000)
    p.add_argument("--skip-eval", action="store_true")
    p.add_argument("--calib-images", type=int, default=500,
                   help="fresh images that calibrate the fit's confidence (offline.evaluation.calibrate); 0: none")
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--head", default=None, choices=HEADS,
                   help="network head (default: offline.learn.network.NetConfig.head)")
    p.add_argument("--fovea-count", type=int, default=60_000,
                   help="fovea training images (60k: about 7 min to render); 0: no fovea stage")
    p.add_argument("--fovea-minutes", type=float, default=DEFAULTS["fovea_minutes"],
                   help="training budget of the fovea's network")
    p.add_argument("--fovea-data", type=Path, default=None, help="fovea dataset folder (default: data/fovea_<tool>)")
    p.add_argument("--shadow-prob", type=float, default=0.0,
                   help="share of both stages' renders with cast shadows (at 256 shadow-map texels; a shadowed "
                        "render costs about 2x); 0: none, as the shipped model")
    a = p.parse_args(argv)

    from offline.learn.export import build_metadata, export_onnx
    from offline.learn.train import (
        TrainConfig,
        compute_targets,
        image_targets,
        lift_geometry,
        load_labels,
        load_training_arrays,
        setup_targets,
        train,
    )
    from offline.sim.datagen import generate
    from offline.sim.robot_mesh import kr6

    name = a.name or ("kr6r900sixx" if a.tool == "gripper" else f"kr6r900sixx_{a.tool}")
    data = a.data or SOURCE_ROOT / "data" / f"train_{a.tool}"
    run = a.out or SOURCE_ROOT / "runs" / name
    t0 = time.time()
    manifest = generate(data, a.count, seed=a.seed, workers=a.workers, resume=True,
                        overrides={"render": {"tool": a.tool, "supersample": 2}, **lights_overrides(a)})
    t_data = time.time() - t0
    if t_data < 60 and manifest.get("generation"):  # an existing dataset was reused: report how long it took
        t_data = float(manifest["generation"]["seconds"])
    fovea = render_fovea(a) if a.fovea_count > 0 else None

    images, q, info = load_training_arrays(data)
    kp_path = SOURCE_ROOT / "models" / f"keypoints_{a.tool}.json"
    net_cfg, model, T_V, P_initial, labels = setup_targets(info, kp_path)
    if a.head:
        net_cfg = replace(net_cfg, head=a.head)
    targets = compute_targets(model, T_V, P_initial, labels, q)
    train_minutes = a.train_minutes
    if train_minutes is None:
        spent = (time.time() - t0) / 60
        train_minutes = a.total_minutes - spent - (a.fovea_minutes if fovea else 0.0) - a.reserve_minutes
        print(f"{spent:.1f} of {a.total_minutes:.0f} min spent on data: the first stage trains {train_minutes:.1f} min")
        note = slow_machine_note(train_minutes, a)
        if note:
            print(note)
        if train_minutes < 1:
            raise SystemExit(f"--total-minutes {a.total_minutes} leaves the first stage {train_minutes:.1f} min "
                             "of training: give more minutes or fewer images")
    cfg = TrainConfig(seed=a.seed, time_budget_min=train_minutes, compile=not a.no_compile)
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
    if fovea:
        fovea_stage(a, md, run, name, fovea, data_seconds=t_data, train_seconds=t_train)
    if a.calib_images > 0:  # the confidence the node publishes, measured on the model's own errors
        from offline.evaluation.calibrate import calibrate

        t2 = time.time()
        cal = calibrate(onnx_path, a.calib_images)
        print(f"calibrated on {a.calib_images} fresh images in {time.time() - t2:.0f} s: sigma_q scale "
              f"{[round(v, 2) for v in cal.sigma_scale['refine']]} (refine)")
    print(f"the calibrated model took {(time.time() - t0) / 60:.1f} min from the start "
          f"(budget {a.total_minutes:.0f} min)")
    if not a.skip_eval:
        from offline.evaluation.evaluate import evaluate, markdown

        default_report = SOURCE_ROOT / "reports" if name == "kr6r900sixx" else SOURCE_ROOT / "reports" / name
        r = evaluate(onnx_path, a.report_dir or default_report, a.eval_random,
                     torch_checkpoint=run / f"{name}.pt")
        print(markdown(r))


def lights_overrides(a) -> dict:
    """The datagen overrides for ``--shadow-prob`` (nothing at 0: the configured lights)."""
    return {"lights": {"shadow_prob": a.shadow_prob, "shadow_size": 256}} if a.shadow_prob > 0 else {}


FOVEA_SIZE = 96


def render_fovea(a) -> tuple[Path, dict, float]:
    """Render the fovea's training data (it needs no first stage: the anchor's error is drawn, not measured):
    (folder, manifest, seconds)."""
    from offline.sim.datagen import generate

    fdata = a.fovea_data or SOURCE_ROOT / "data" / f"fovea_{a.tool}"
    size = FOVEA_SIZE
    t0 = time.time()
    manifest = generate(fdata, a.fovea_count, seed=a.seed, workers=a.workers, resume=True,
                        overrides={"render": {"tool": a.tool, "supersample": 2, "width": size, "height": size},
                                   "fovea": {"enabled": True, "size": size},
                                   "distractors": {"occluder_prob": 0.3}, **lights_overrides(a)})
    t_data = time.time() - t0
    if t_data < 60 and manifest.get("generation"):
        t_data = float(manifest["generation"]["seconds"])
    return fdata, manifest, t_data


def fovea_stage(a, md, run: Path, name: str, fovea: tuple[Path, dict, float], data_seconds: float,
                train_seconds: float) -> None:
    """Train the fovea's network on its rendered data and export it beside the main model (updating the metadata)."""
    import torch

    from offline.learn.export import export_fovea
    from offline.learn.train import TrainConfig
    from offline.learn.train_fovea import fovea_net_config, prepare_data
    from offline.learn.train_fovea import train as train_fovea

    fdata, manifest, t_data = fovea
    kp_path = SOURCE_ROOT / "models" / f"keypoints_{a.tool}.json"
    images, tgt, R, z0, spec, sel = prepare_data(fdata, kp_path)
    net_cfg = fovea_net_config(spec, len(sel))
    cfg = TrainConfig(seed=a.seed, time_budget_min=a.fovea_minutes, compile=not a.no_compile)
    t1 = time.time()
    frun = run / "fovea"
    net = train_fovea(images, tgt, R, z0, spec, net_cfg, cfg, frun)
    t_train = time.time() - t1
    del images, tgt
    md.extra.setdefault("training", {})["fovea"] = {
        "dataset": str(fdata), "images": int(manifest["count"]), "seed": a.seed, "data_seconds": round(t_data, 1),
        "train_seconds": round(t_train, 1), "train_config": cfg.__dict__, "net": net_cfg.to_dict(),
        "parameters": sum(p.numel() for p in net.parameters()), "datagen_config": manifest["config"]}
    md.extra["training"]["total_seconds"] = round(data_seconds + train_seconds + t_data + t_train, 1)
    path = export_fovea(net, md, spec, sel, a.model_dir)
    torch.save({"net": net.state_dict(), "cfg": net_cfg.to_dict(), "fovea": spec.to_dict(),
                "keypoint_index": sel.tolist()}, run / f"{name}_fovea.pt")
    print(f"exported {path} ({path.stat().st_size / 1e6:.1f} MB); fovea data {t_data / 60:.1f} min, "
          f"training {t_train / 60:.1f} min")


if __name__ == "__main__":
    main()
