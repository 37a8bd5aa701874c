"""Write ``models/MODEL_CARD.md`` from the model metadata, its training log and its evaluation.

    python -m offline.evaluation.model_card --model models/kr6r900sixx.onnx \\
        --run runs/kr6r900sixx --eval reports/evaluation.json

The shipped card was written from run v2's training folder with run v3's notes (docs/performance.md has both runs).
"""
from __future__ import annotations

import argparse
import csv
import json
from pathlib import Path

import numpy as np

from armpose_ros.metadata import ModelMetadata

HEATMAP = ("a feature pyramid to 1/{s} of the input and, per viewpoint and keypoint, a heatmap and a depth map "
           "(1x1 convolution); a soft-argmax reads pixel and depth, the calibrated camera lifts them to 3-D and "
           "`T_V` carries them into each viewpoint frame, all inside the ONNX graph (the n clouds come from n "
           "independent heads). Deviation from the paper, which regresses the coordinates directly: that form "
           "(`--head regression`, run v0 of 2026-12-12, docs/performance.md) reached only ~100 mm mean point error "
           "in the same CPU budget.")
COORD = ("a feature pyramid to 1/{s} of the input; per keypoint a small map, flattened, and a shared MLP give a "
         "distribution over the image columns and one over the rows ({k} bins per pixel; SimCC-style coordinate "
         "classification) and one depth per viewpoint; 1-D soft-argmaxes read the pixel, the calibrated camera lifts "
         "it to 3-D and `T_V` carries it into each viewpoint frame, all inside the ONNX graph. The pixel is shared "
         "by the n viewpoints (one camera sees one point), each keeps its own depth. Deviation from the paper, which "
         "regresses the coordinates directly: that form (`--head regression`, run v0 of 2026-12-12 in "
         "docs/performance.md) reached only ~100 mm mean point error in the same CPU budget.")
REGRESSION = "a whole-map convolution head (fully convolutional); output de-normalized inside the graph."


def head_text(net: dict) -> str:
    head = net.get("head", "regression")  # v0 metadata predates `head`
    if head == "heatmap":
        return HEATMAP.format(s=net.get("heatmap_stride"))
    if head == "coord":
        return COORD.format(s=net.get("heatmap_stride"), k=net.get("coord_bins_per_px"))
    return REGRESSION


def fovea_files(model: Path, md: ModelMetadata) -> list[str]:
    if md.fovea is None:
        return []
    f, sp = md.fovea, md.fovea.spec
    path = model.parent / f.file
    size = f" ({path.stat().st_size / 1e6:.1f} MB)" if path.is_file() else ""
    return [f"- `{f.file}`{size}, the wrist fovea's second stage (`armpose_ros/fovea.py`): input `{f.input_name}` "
            f"(N x 3 x {sp.size} x {sp.size}), a view of the full-resolution camera image around the first stage's "
            f"wrist keypoints, +-{sp.half_width_m} m at their centroid; output `{f.output_name}`: fovea pixel and "
            f"depth offset of the {len(f.keypoint_index)} keypoints on {', '.join(sp.links)}, which replace the first "
            "stage's before the fit."]


def fovea_training(fv: dict | None) -> list[str]:
    if not fv:
        return []
    net, tc = fv.get("net", {}), fv.get("train_config", {})
    an = fv.get("datagen_config", {}).get("fovea", {})
    return [f"- Fovea network ({fv.get('parameters', 0) / 1e6:.2f} M parameters): the same encoder, pyramid and "
            f"coordinate head at {net.get('input_size')} px, one depth offset per keypoint; trained on "
            f"{fv.get('images')} fovea renders (seed {fv.get('seed')}; {fv.get('data_seconds', 0) / 60:.1f} min to "
            f"render) whose anchors carry the first stage's error (std {an.get('anchor_noise_m')} m, "
            f"{100 * an.get('outlier_prob', 0):.0f} % with {an.get('outlier_noise_m')} m); "
            f"{fv.get('train_seconds', 0) / 60:.1f} min (budget {minutes(tc.get('time_budget_min'))} min)."]


def rewrite_lines(model: Path, md: ModelMetadata) -> list[str]:
    """The exact graph rewrites (``offline.learn.graph_rewrite``) each ONNX file records."""
    import onnx

    from offline.learn.graph_rewrite import REWRITES_KEY

    files = [model] + ([model.parent / md.fovea.file] if md.fovea is not None else [])
    done = []
    for f in files:
        if f.is_file():
            props = {p.key: p.value for p in onnx.load(str(f), load_external_data=False).metadata_props}
            if REWRITES_KEY in props:
                done.append(f"`{f.name}`: {props[REWRITES_KEY]}")
    if not done:
        return []
    return ["- Exact graph rewrites after the export (`offline.learn.graph_rewrite`: the same weights and outputs, "
            "checked by running both graphs; onnxruntime runs them faster): " + "; ".join(done) + "."]


def onnx_weights(model: Path) -> int:
    """Weights stored in the ONNX graph (batch norm folded; includes the small fixed geometry tensors)."""
    import numpy as np
    import onnx

    return int(sum(np.prod(t.dims) for t in onnx.load(str(model)).graph.initializer))


def calibration_lines(md: ModelMetadata) -> list[str]:
    c = md.calibration
    if c is None:
        return ["- Confidence: not calibrated (the fit's covariance as it is, which assumes independent point "
                "errors and overstates the confidence of a network's correlated ones)."]
    return [f"- Confidence calibrated on {c.images} fresh renders (seed {c.seed}, "
            "`python -m offline.evaluation.calibrate`): "
            "the fit's sigma_q times " + ", ".join(f"{v:.2f}" for v in c.sigma_scale.get("refine", ()))
            + " (joints 1-6, refine mode)."]


def minutes(v) -> str:
    """A budget in minutes as the card prints it: one decimal (the pipeline derives it from a total)."""
    return "?" if v is None else f"{float(v):.1f}"


def epochs_text(rows) -> str:
    """Epochs trained: whole ones, or with the last partial one as a fraction (its time over a full epoch's)."""
    if not rows:
        return "0 epochs"
    if len(rows) == 1:
        return "1 epoch"
    try:
        full = float(np.median([float(r["epoch_s"]) for r in rows[:-1]]))
        last = float(rows[-1]["epoch_s"])
    except (KeyError, ValueError):
        return f"{len(rows)} epochs"
    n = len(rows) - 1 + min(1.0, last / full) if full > 0 else len(rows)
    return f"{n:.1f} epochs" if abs(n - round(n)) > 0.05 else f"{round(n)} epochs"


def card(model: Path, run: Path | None, evaluation: Path, notes: Path | None = None) -> str:
    md = ModelMetadata.load(model.with_suffix(".json"))
    tr = md.extra.get("training", {})
    ev = json.loads(evaluation.read_text())
    rows = list(csv.DictReader((run / "log.csv").open())) if run and (run / "log.csv").is_file() else []
    dg = tr.get("datagen_config", {})
    net = tr.get("net", {})
    jit = dg.get("camera_jitter", {})
    tc = tr.get("train_config", {})
    net_params = tr.get("parameters") or onnx_weights(model)
    lines = [
        f"# Model card: `{model.name}`", "",
        "Perspective generator for the KUKA KR 6 R900 sixx (paper section III.A): one 640x480 RGB image from the "
        "calibrated camera in `config/camera.yaml` -> the arm's keypoint cloud at "
        f"{len(md.viewpoints)} viewpoints ({' x '.join(map(str, md.output_shape))}, metres, viewpoint frames). "
        "The runtime (`armpose_ros`) fits the joint angles from it; it is a backup check of the encoders, not a "
        "replacement.", "",
        "## Files", "",
        f"- `{model.name}` ({model.stat().st_size / 1e6:.1f} MB), ONNX, input `{md.input_name}` "
        f"(N x 3 x {md.input.height} x {md.input.width}, RGB, normalized), output `{md.output_name}`.",
        f"- `{model.with_suffix('.json').name}`: kinematics, tool `{md.tool.name}`, viewpoints, camera, the input "
        f"crop {list(md.input.crop)} of the camera image, normalization, {len(md.keypoints)} keypoints.",
        *fovea_files(model, md), *rewrite_lines(model, md), "",
        "## Data", "",
        f"- {tr.get('images', '?')} synthetic images rendered with MuJoCo (EGL, llvmpipe) from the real KR6 visual "
        f"meshes of `rtb-data`, tool `{md.tool.name}`, at {md.input.width}x{md.input.height} through the workspace "
        f"crop, supersampled {dg.get('render', {}).get('supersample', 1)}x; seed {tr.get('seed', '?')}; generation "
        f"took {tr.get('data_seconds', 0) / 60:.1f} min on 2 cores.",
        "- Domain randomization (`config/datagen.yaml`, as recorded in the metadata): calibration jitter "
        f"({jit.get('translation', '?')} m, {jit.get('rotation_deg', '?')} deg, focal and principal point), "
        "distractors and occluders between camera and arm, robot and scene colour intensity, procedural wall "
        "and floor textures, 1-4 lights, image noise and blur; valid poses only (no self-collision, no floor "
        "contact).",
        "- Training augmentation on top: colour, contrast, saturation, gain, cutout, noise"
        + (f", +-{tc.get('shift_px')} px shift, +-{100 * tc.get('scale', 0):.0f} % scale." if tc.get("shift_px") else
           " (no image shift or scale: the head reads pixels)."), "",
        "## Training", "",
        f"- Network ({net_params / 1e6:.2f} M parameters): residual encoder, widths {net.get('widths')}, blocks "
        f"{net.get('blocks')}, " + head_text(net),
        f"- `python -m offline.learn.pipeline` (seed {tr.get('seed', '?')}); AdamW, batch "
        f"{tr.get('train_config', {}).get('batch', '?')}, peak lr {tr.get('train_config', {}).get('lr', '?')}, warm-up "
        f"+ cosine over a wall-time budget of {minutes(tr.get('train_config', {}).get('time_budget_min'))} min; "
        + ("fp32" if tr.get("train_config", {}).get("precision") == "fp32" else "bf16 autocast")  # older runs: bf16
        + ", channels_last, 2 threads, CPU only.",
        f"- Training time: {tr.get('train_seconds', 0) / 60:.1f} min ({epochs_text(rows)})"
        + (f"; final validation mean point error {float(rows[-1]['val_error_mm']):.1f} mm." if rows else "."),
        *fovea_training(tr.get("fovea")),
        f"- Code version: {tr.get('code_version', {})}",
        *calibration_lines(md), "",
        "## Measured accuracy (`reports/evaluation.md`)", "",
        f"Fresh 640x480 renders from evaluation seeds, through the runtime path; {ev['n_sweep']} sweep images and "
        f"{ev['n_random']} random images.", "",
        "| mode | set | A1 | A2 | A3 | A4 | A5 | A6 |", "|---|---|---:|---:|---:|---:|---:|---:|"]
    for m, r in ev["modes"].items():
        lines.append(f"| {m} | sweep RMSE (deg) | " + " | ".join(f"{v:.2f}" for v in r["sweep_rmse_deg"]) + " |")
        lines.append(f"| {m} | random RMSE (deg) | " + " | ".join(f"{v:.2f}" for v in r["random_rmse_deg"]) + " |")
        gt90 = [r["table_II"][str(k)][">90"]["rmse"] for k in range(1, 7)]
        lines.append(f"| {m} | visibility > 90 % RMSE (deg) | "
                     + " | ".join("–" if v is None else f"{v:.2f}" for v in gt90) + " |")
        if "random_rmse_twin_resolved_deg" in r:  # the wrist twin taken nearer the truth (as the monitor does)
            lines.append(f"| {m} | random RMSE, wrist twin resolved (deg) | "
                         + " | ".join(f"{v:.2f}" for v in r["random_rmse_twin_resolved_deg"]) + " |")
    ref = ev["modes"].get("refine", next(iter(ev["modes"].values())))
    lines += ["", f"ADD (refine): mean {ref['ADD_mean_mm']:.1f} mm, AUC 0-100 mm {ref['ADD_AUC_0_100mm']:.3f}."]
    tl = ev.get("tools")
    if tl:  # the same images with another tool on the flange
        lines += ["", f"With and without the tool ({tl['mode']}, the first {tl['images']} random images rendered "
                  "again with each tool; RMSE in deg, wrist twin resolved):", "",
                  "| tool | A1 | A2 | A3 | A4 | A5 | A6 | ADD mean (mm) |", "|---|---:|---:|---:|---:|---:|---:|---:|"]
        for name, t in tl["sets"].items():
            lines.append(f"| `{name}`{' (trained)' if name == tl['trained_with'] else ''} | "
                         + " | ".join(f"{v:.2f}" for v in t["random_rmse_twin_resolved_deg"])
                         + f" | {t['ADD_mean_mm']:.1f} |")
    sh = ev.get("shadows")
    if sh:  # the same images with every light casting shadows
        lines += ["", f"With and without cast shadows ({sh['mode']}, the first {sh['images']} random images rendered "
                  "again with every light casting shadows; RMSE / MAE in deg, wrist twin resolved):", "",
                  "| lighting | A1 | A2 | A3 | A4 | A5 | A6 | ADD mean (mm) |",
                  "|---|---:|---:|---:|---:|---:|---:|---:|"]
        for name, t in sh["sets"].items():
            lines.append(f"| {name} | " + " | ".join(
                f"{a:.1f} / {b:.1f}" for a, b in zip(t["random_rmse_twin_resolved_deg"],
                                                     t["random_mae_twin_resolved_deg"], strict=True))
                         + f" | {t['ADD_mean_mm']:.1f} |")
    va = ev.get("view_angle")
    if va:  # the error by how the joint moves the arm relative to the line of sight
        lines += ["", f"By viewing direction ({va['mode']}, random set, wrist twin resolved; MAE in deg): abs cos "
                  "of the angle between the joint's axis and the camera ray to it, at the true pose; near 0 the joint "
                  "moves the links after it in depth, near 1 across the image.", "",
                  "| abs cos | A1 | A2 | A3 | A4 | A5 | A6 |", "|---|---:|---:|---:|---:|---:|---:|"]
        for b in va["bins"]:
            lines.append(f"| {b['cos'][0]:.1f}-{b['cos'][1]:.1f} | " + " | ".join(
                "–" if v is None else f"{v:.1f} ({n})" for v, n in zip(b["mae_deg"], b["count"], strict=True)) + " |")
    lines += ["",
              "## Limits", "",
              "- Trained for this camera placement only; a new placement needs new data and training.",
              "- One camera sees depth poorly: joints 2 and 3 are read worst when they move the arm along the line "
              "of sight (see the viewing-direction table); place the camera so the arm's usual working plane is "
              "seen side on.",
              "- Synthetic data only: not yet validated on real images.",
              *(_shadow_limit(sh) if sh else []),
              "- Joint 6 is seen only through the tool; angles 360 deg apart look the same (the node tracks the "
              "previous estimate to pick the representative).", ""]
    if notes is not None:
        lines += [notes.read_text().rstrip(), ""]
    return "\n".join(lines)


def _shadow_limit(sh: dict) -> list[str]:
    """A Limits line when the model reads shadowed images clearly worse (joints 1-3 MAE up by more than a third)."""
    a, b = (np.asarray(sh["sets"][k]["random_mae_twin_resolved_deg"][:3]) for k in ("as configured", "cast shadows"))
    if not np.all(b > 1.33 * a):
        return []
    seen = sh.get("trained_shadow_prob")
    return [f"- Cast shadows: the training renders had {'none' if seen == 0 else f'{seen:.0%}'}, and with every light "
            f"casting shadows the joint 1-3 MAE goes from {' / '.join(f'{v:.1f}' for v in a)} to "
            f"{' / '.join(f'{v:.1f}' for v in b)} deg (the lighting table above); a cell with hard shadows on the "
            "arm needs a model trained with them."]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--model", type=Path, default=Path("models/kr6r900sixx.onnx"))
    p.add_argument("--run", type=Path, default=None)
    p.add_argument("--eval", type=Path, default=Path("reports/evaluation.json"))
    p.add_argument("--out", type=Path, default=Path("models/MODEL_CARD.md"))
    p.add_argument("--notes", type=Path, default=None, help="markdown appended to the card (provenance, status)")
    a = p.parse_args(argv)
    a.out.write_text(card(a.model, a.run, a.eval, a.notes))
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
