"""Record a training campaign, run after run, as one CSV row each and a plot of error against training cost.

The model is retrained in runs that continue one another; whether another hour of training is worth it
shows only when every run is measured the same way: on one fixed set of fresh renders (seed
:data:`CAMPAIGN_SEED_BASE`, disjoint from training, the evaluation and the calibration), through the
runtime path of ``offline.evaluation.evaluate``, against the training it has had so far (CPU hours and
images, read from the run folder's ``log.csv`` files and the model's metadata).

    python -m offline.learn.campaign record --model runs/c1/models/kr6r900sixx.onnx --run runs/c1 \\
        --name c1 --commit abc1234                                  # 500 fresh renders
    python -m offline.learn.campaign record ... --name c2 --run runs/c2 --resume-of c1   # cumulative over c1
    python -m offline.learn.campaign plot                            # reports/campaign.png from the csv
    python -m offline.learn.campaign ship-check --name c2           # better than the shipped model everywhere?
"""
from __future__ import annotations

import argparse
import csv
import datetime
import hashlib
import json
import math
import os
import sys
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from armpose_ros.paths import SOURCE_ROOT  # noqa: E402

CAMPAIGN_SEED_BASE = 7_000_001  # training: small seeds; evaluation 1_000_003; calibration 3_000_017
DEFAULT_CSV = SOURCE_ROOT / "reports" / "campaign.csv"
DEFAULT_PNG = SOURCE_ROOT / "reports" / "campaign.png"
MODE = "refine"
JOINTS = tuple(f"j{j}" for j in range(1, 7))
T2_BINS = {"30": "30", "50": "50", "70": "70", ">90": "gt90"}  # evaluate.BINS name -> column suffix

# cumulative over the runs a row continues (--resume-of), beside this run's own ("run_" prefix)
ADDITIVE = ("cpu_hours", "train_hours", "images_seen", "fovea_images_seen")
COLUMNS = (
    ["name", "date", "commit", "run", "model", "resume_of", "eval_seed", "eval_images",
     *ADDITIVE, "distinct_images", "fovea_distinct_images", *(f"run_{k}" for k in ADDITIVE),
     "epochs", "fovea_epochs", "val_mm", "val_mm_last", "fovea_val_mm", "datasets", "fovea_datasets"]
    + [f"{stat}_{j}" for stat in ("mae", "median", "mae_tw", "median_tw") for j in JOINTS]
    + [f"t2_{j}_{b}" for j in JOINTS for b in T2_BINS.values()]
)


class CampaignError(ValueError):
    """A record the csv or the run folder cannot take, with what to do about it."""


# ---------------------------------------------------------------- the run folder: training cost


def read_log(path: Path) -> dict | None:
    """A training log (``log.csv`` of ``offline.learn.train`` or ``train_fovea``): epochs, wall hours (its clock,
    which a ``--resume`` continues), images seen (steps x batch = img_per_s x epoch_s), best and last validation
    mean point error (mm).  None when there is no log."""
    if not path.is_file():
        return None
    rows = list(csv.DictReader(path.open()))
    if not rows:
        raise CampaignError(f"{path} has no epochs")
    val = [float(r["val_error_mm"]) for r in rows]
    return {"epochs": len(rows), "hours": float(rows[-1]["elapsed_min"]) / 60.0,
            "images": int(sum(round(float(r["img_per_s"]) * float(r["epoch_s"])) for r in rows)),
            "val_best": min(val), "val_last": val[-1]}


def _threads(run_dir: Path, train_config: dict | None) -> int:
    """Torch threads the stage trained with: its ``train_info.json`` (offline.learn.train), else the metadata's
    ``train_config`` (offline.learn.pipeline), else TrainConfig's default."""
    info = run_dir / "train_info.json"
    if info.is_file():
        t = json.loads(info.read_text()).get("config", {}).get("threads")
        if t:
            return int(t)
    if train_config and train_config.get("threads"):
        return int(train_config["threads"])
    from offline.learn.train import TrainConfig

    return TrainConfig.threads


def datasets_of(training: dict | None, given: int | None, name: str) -> dict[str, int]:
    """``{key: images}`` of the data a stage trained on; the key names the image set (a render is a function of
    the datagen config, the seed and its index), so runs on the same data count its images once.  From the
    metadata's ``training`` block (``dataset``, ``images``, ``seed``, ``datagen_config``), the dataset's
    ``manifest.json`` filling in what it lacks; ``given`` (--distinct) when set or when neither says."""
    if given is not None:
        return {f"given-{name}": int(given)}
    training = training or {}
    manifest = {}
    if training.get("dataset"):
        p = Path(training["dataset"]) / "manifest.json"
        if p.is_file():
            manifest = json.loads(p.read_text())
    count = training.get("images", manifest.get("count"))
    config = training.get("datagen_config", manifest.get("config"))
    seed = training.get("seed", manifest.get("seed"))
    if count is None:
        return {}
    digest = hashlib.sha1(json.dumps(config, sort_keys=True).encode()).hexdigest()[:10] if config else "unknown"
    return {f"{seed}-{digest}": int(count)}


def _format_datasets(d: dict[str, int]) -> str:
    return ";".join(f"{k}={v}" for k, v in sorted(d.items()))


def _parse_datasets(s: str) -> dict[str, int]:
    return {k: int(v) for k, v in (p.split("=") for p in s.split(";") if p)}


def _union(a: dict[str, int], b: dict[str, int]) -> dict[str, int]:
    return {k: max(a.get(k, 0), b.get(k, 0)) for k in {*a, *b}}


def training_cost(run: Path, md, name: str, distinct: int | None = None, fovea_run: Path | None = None) -> dict:
    """This run's own training figures from its folder (``log.csv``, ``fovea/log.csv``, or ``fovea_run``'s
    ``log.csv``: a fovea trained in a run of its own, ``offline.learn.stream --stage fovea``) and the model's
    metadata."""
    first = read_log(run / "log.csv")
    if first is None:
        raise CampaignError(f"{run / 'log.csv'} not found: --run must be the folder offline.learn.train (or the "
                            "pipeline's --out) wrote")
    fovea_dir = Path(fovea_run) if fovea_run is not None else run / "fovea"
    fovea = read_log(fovea_dir / "log.csv")
    if fovea_run is not None and fovea is None:
        raise CampaignError(f"--fovea-run {fovea_run}: no log.csv there")
    training = md.extra.get("training") or {}
    ftraining = training.get("fovea")
    if md.fovea is not None and fovea is None:
        print(f"note: the model has a fovea but {fovea_dir / 'log.csv'} is missing: its training is not "
              "counted", file=sys.stderr)
    ds = datasets_of(training, distinct, name)
    if not ds:
        raise CampaignError("the model's metadata names no training data (extra.training.images or a dataset "
                            "with a manifest.json): give --distinct N, the distinct images this run trained on")
    fds = datasets_of(ftraining, None, name) if fovea is not None else {}
    cpu = first["hours"] * _threads(run, training.get("train_config"))
    if fovea is not None:
        cpu += fovea["hours"] * _threads(fovea_dir, (ftraining if isinstance(ftraining, dict) else {}).get(
            "train_config"))
    return {"cpu_hours": cpu, "train_hours": first["hours"] + (fovea["hours"] if fovea else 0.0),
            "images_seen": first["images"], "fovea_images_seen": fovea["images"] if fovea else 0,
            "epochs": first["epochs"], "fovea_epochs": fovea["epochs"] if fovea else 0,
            "val_mm": first["val_best"], "val_mm_last": first["val_last"],
            "fovea_val_mm": fovea["val_best"] if fovea else None, "datasets": ds, "fovea_datasets": fds}


def cumulative(own: dict, run: Path, prev: dict | None) -> dict:
    """The row's training columns: this run's plus the row it continues.  When that row is the same run folder
    (``train --resume``: its log goes on), its own share is already in this log and is not counted twice."""
    out = {f"run_{k}": own[k] for k in ADDITIVE}
    same = prev is not None and prev["run"] == str(run)
    for k in ADDITIVE:
        base = 0.0 if prev is None else float(prev[k]) - (float(prev[f"run_{k}"]) if same else 0.0)
        out[k] = base + own[k]
    for k in ("images_seen", "fovea_images_seen", "run_images_seen", "run_fovea_images_seen"):
        out[k] = int(round(out[k]))
    for k in ("datasets", "fovea_datasets"):
        d = own[k] if prev is None else _union(_parse_datasets(prev[k]), own[k])
        out[k] = _format_datasets(d)
        out[k.replace("datasets", "distinct_images")] = sum(d.values())
    return out


# ---------------------------------------------------------------- the fixed held-out set: accuracy


def accuracy(model: Path, images: int, seed: int = CAMPAIGN_SEED_BASE, progress: bool = True) -> dict:
    """Errors of the model (and its fovea, when the metadata names one) on ``images`` fresh renders of ``seed``,
    fit mode ``refine``: MAE / median per joint, plain and wrist twin resolved, and the Table II cells (plain,
    as the paper's), as the row's columns."""
    from armpose_ros.inference import PerspectiveGeneratorRuntime
    from offline.evaluation.evaluate import (
        TestRenderer,
        angle_errors,
        make_fitters,
        run_set,
        table_ii,
        twin_resolved_errors,
    )

    runtime = PerspectiveGeneratorRuntime(model, threads=2)
    md = runtime.metadata
    fitters = make_fitters(md)
    fitters = {m: fitters[m] for m in ("paper", MODE)}  # run_set reads the dof from "paper"
    renderer = TestRenderer(md.tool.name, seed)
    try:
        s = run_set(runtime, fitters, renderer, np.arange(images), None, progress=progress)
    finally:
        renderer.close()
    e = angle_errors(s["q"][MODE], s["q_true"])
    e_tw = twin_resolved_errors(md.robot, s["q"][MODE], s["q_true"])
    out = {}
    for stat, a in (("mae", e.mean(0)), ("median", np.median(e, 0)), ("mae_tw", e_tw.mean(0)),
                    ("median_tw", np.median(e_tw, 0))):
        out.update({f"{stat}_{j}": float(v) for j, v in zip(JOINTS, a, strict=True)})
    t2 = table_ii(e, s["visibility"])
    for link, j in enumerate(JOINTS, start=1):
        for b, col in T2_BINS.items():
            out[f"t2_{j}_{col}"] = t2[link][b]["rmse"]
    return out


# ---------------------------------------------------------------- the csv


def read_rows(path: Path) -> list[dict]:
    """The campaign's rows; a csv whose header is not :data:`COLUMNS` is refused (not appended to)."""
    if not path.is_file():
        return []
    with path.open(newline="") as f:
        r = csv.DictReader(f)
        header = r.fieldnames or []
        if header != COLUMNS:
            missing = [c for c in COLUMNS if c not in header]
            extra = [c for c in header if c not in COLUMNS]
            what = (f"missing {missing}, unknown {extra}" if missing or extra else "the same ones in another order")
            raise CampaignError(f"{path} has other columns than this tool writes ({what}): not appending to it; "
                                "record into a new --csv, or move the old one aside")
        return list(r)


def _cell(v) -> str:
    if v is None:
        return ""
    if isinstance(v, float | np.floating):
        return "" if not math.isfinite(v) else f"{float(v):.6g}"
    return str(v)


def write_rows(path: Path, rows: list[dict]) -> None:
    """All rows in the fixed column order, written to a temporary file first (a crash leaves the old csv)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    with tmp.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=COLUMNS)
        w.writeheader()
        for r in rows:
            w.writerow({c: _cell(r.get(c)) for c in COLUMNS})
    tmp.replace(path)


def record(model: Path, run: Path, name: str, commit: str = "", images: int = 500, seed: int = CAMPAIGN_SEED_BASE,
           csv_path: Path = DEFAULT_CSV, png: Path | None = DEFAULT_PNG, resume_of: str | None = None,
           distinct: int | None = None, progress: bool = True, cpu_hours: float | None = None,
           fovea_run: Path | None = None) -> dict:
    """Evaluate ``model`` on the campaign's set, add this run's training to the row it continues, and put the
    row into the csv (replacing a row of the same name, in its place); then redraw the plot.  Returns the row."""
    model, run = Path(model), Path(run).resolve()
    if not model.is_file():
        raise CampaignError(f"--model {model}: no such file")
    rows = read_rows(csv_path)  # refuse a foreign csv before minutes of rendering
    by_name = {r["name"]: r for r in rows}
    if resume_of is not None and resume_of == name:
        raise CampaignError(f"--resume-of {resume_of}: a run cannot continue itself")
    if resume_of is not None and resume_of not in by_name:
        raise CampaignError(f"--resume-of {resume_of}: no such row in {csv_path} (rows: {sorted(by_name)})")
    others = [r for r in rows if r["name"] != name]
    if others and (others[-1]["eval_seed"], others[-1]["eval_images"]) != (str(seed), str(images)):
        print(f"note: {others[-1]['name']} was evaluated on {others[-1]['eval_images']} images of seed "
              f"{others[-1]['eval_seed']}, this row on {images} of seed {seed}: the errors are not comparable",
              file=sys.stderr)
    from armpose_ros.inference import ModelFiles
    from armpose_ros.metadata import ModelMetadata

    md = ModelMetadata.load(ModelFiles.beside(model).metadata)
    own = training_cost(run, md, name, distinct, fovea_run)  # before the evaluation: a missing log fails at once
    if cpu_hours is not None:  # measured (the processes' CPU time), not each stage's wall clock x its threads
        own["cpu_hours"] = float(cpu_hours)
    errors = accuracy(model, images, seed, progress)
    row = {"name": name, "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d"),
           "commit": commit, "run": str(run), "model": str(model), "resume_of": resume_of or "",
           "eval_seed": seed, "eval_images": images,
           **{k: own[k] for k in ("epochs", "fovea_epochs", "val_mm", "val_mm_last", "fovea_val_mm")},
           **cumulative(own, run, by_name.get(resume_of)), **errors}
    if name in by_name:
        i = next(k for k, r in enumerate(rows) if r["name"] == name)
        later = [r["name"] for r in rows if r["resume_of"] == name]
        if later:
            print(f"note: {later} continue {name}: their cumulative columns still add the old {name}; record "
                  "them again", file=sys.stderr)
        rows[i] = row
    else:
        rows.append(row)
    write_rows(csv_path, rows)
    if png is not None:
        plot(csv_path, png)
    return row


# ---------------------------------------------------------------- the ship rule

SHIPPED = SOURCE_ROOT / "models" / "kr6r900sixx.onnx"
DEFAULT_REFERENCE = SOURCE_ROOT / "reports" / "campaign_shipped.json"


def _digest(path: Path) -> str:
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()[:16]


def shipped_accuracy(model: Path = SHIPPED, images: int = 500, seed: int = CAMPAIGN_SEED_BASE,
                     cache: Path = DEFAULT_REFERENCE, progress: bool = True) -> dict:
    """The shipped model's errors on the campaign's set (the bar a candidate must clear), measured once per model
    file (its digest) and set, kept in ``cache``."""
    key = {"model": Path(model).name, "sha256_16": _digest(model), "eval_seed": seed, "eval_images": images}
    if cache.is_file():
        d = json.loads(cache.read_text())
        if {k: d.get(k) for k in key} == key:
            return d["errors"]
    errors = accuracy(model, images, seed, progress)
    cache.parent.mkdir(parents=True, exist_ok=True)
    cache.write_text(json.dumps({**key, "date": datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d"),
                                 "errors": errors}, indent=1) + "\n")
    return errors


def ship_check(row: dict, shipped: dict) -> dict:
    """The ship rule's first half, on the held-out set: better than the shipped model on every joint (MAE, wrist
    twin resolved).  The second half (the monitor re-tuned on healthy bags, the long fault benchmark passing
    again) runs on the candidate once this holds."""
    joints = {j: {"candidate": float(row[f"mae_tw_{j}"]), "shipped": float(shipped[f"mae_tw_{j}"])}
              for j in JOINTS}
    for v in joints.values():
        v["better"] = v["candidate"] < v["shipped"]
    return {"name": row["name"], "better_on_every_joint": all(v["better"] for v in joints.values()),
            "joints": joints}


# ---------------------------------------------------------------- the plot


def _num(v) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def plot(csv_path: Path = DEFAULT_CSV, png: Path = DEFAULT_PNG) -> None:
    """Validation error and twin-resolved MAE per joint against cumulative CPU hours, one point per row."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_rows(csv_path)
    if not rows:
        raise CampaignError(f"{csv_path}: no rows to plot")
    rows = sorted(rows, key=lambda r: _num(r["cpu_hours"]))
    x = np.array([_num(r["cpu_hours"]) for r in rows])
    fig, (a0, a1) = plt.subplots(1, 2, figsize=(11, 4))
    a0.plot(x, [_num(r["val_mm"]) for r in rows], "o-", color="k")
    for xi, r in zip(x, rows, strict=True):
        a0.annotate(r["name"], (xi, _num(r["val_mm"])), textcoords="offset points", xytext=(4, 4), fontsize=8)
    a0.set_ylabel("first stage validation mean point error (mm)")
    for j in JOINTS:
        a1.plot(x, [_num(r[f"mae_tw_{j}"]) for r in rows], "o-", ms=4, label=j)
    a1.set_ylabel(f"MAE (deg), {MODE}, wrist twin resolved")
    a1.legend(fontsize=8, ncol=2)
    n, seed = rows[-1]["eval_images"], rows[-1]["eval_seed"]
    a1.set_title(f"{n} fresh renders, seed {seed}", fontsize=9)
    for a in (a0, a1):
        a.set_xlabel("cumulative training CPU hours (wall hours x threads)")
        a.grid(True, alpha=0.3)
    fig.suptitle("Training campaign")
    fig.tight_layout()
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=100)
    plt.close(fig)


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    r = sub.add_parser("record", help="evaluate a run's model and record its row")
    r.add_argument("--model", required=True, type=Path, help="the run's exported ONNX model (metadata beside it)")
    r.add_argument("--run", required=True, type=Path, help="the run folder: log.csv (and fovea/log.csv)")
    r.add_argument("--name", required=True, help="the row's name; recording a name again replaces its row")
    r.add_argument("--commit", default="", help="the code's short commit hash")
    r.add_argument("--images", type=int, default=500, help="fresh renders of the held-out set")
    r.add_argument("--seed", type=int, default=CAMPAIGN_SEED_BASE, help="the held-out set's seed (keep it fixed)")
    r.add_argument("--fovea-run", default=None, type=Path,
                   help="the fovea's own run folder (offline.learn.stream --stage fovea), when it is not --run's "
                        "fovea/; a fovea-only run gives --run the first stage's unchanged folder, the row it "
                        "continues has the same, so that stage is not counted twice")
    r.add_argument("--resume-of", default=None, help="the row this run continues: its training is added")
    r.add_argument("--distinct", type=int, default=None,
                   help="distinct training images of this run, when the model's metadata does not say")
    r.add_argument("--cpu-hours", type=float, default=None,
                   help="this run's training CPU hours as measured (default: each stage's wall clock x its threads, "
                        "an upper bound on a shared machine); with --fovea-run and an unchanged first stage, "
                        "both stages' (the first stage's share of the continued row is taken out again)")
    r.add_argument("--no-progress", action="store_true")
    c = sub.add_parser("ship-check", help="is a row's model better than the shipped one on every joint?")
    c.add_argument("--name", required=True, help="the candidate's row")
    c.add_argument("--shipped", type=Path, default=SHIPPED, help="the shipped model (its errors are cached)")
    c.add_argument("--no-progress", action="store_true")
    for s in (r, c, sub.add_parser("plot", help="draw the plot from the csv")):
        s.add_argument("--csv", type=Path, default=DEFAULT_CSV)
        s.add_argument("--png", type=Path, default=DEFAULT_PNG)
    a = p.parse_args(argv)
    try:
        if a.cmd == "record":
            row = record(a.model, a.run, a.name, a.commit, a.images, a.seed, a.csv, a.png, a.resume_of, a.distinct,
                         progress=not a.no_progress, cpu_hours=a.cpu_hours, fovea_run=a.fovea_run)
            print(", ".join(f"{k}={_cell(row[k])}" for k in ("name", "cpu_hours", "images_seen", "distinct_images",
                                                              "val_mm", *(f"mae_tw_{j}" for j in JOINTS))))
        elif a.cmd == "ship-check":
            rows = {r["name"]: r for r in read_rows(a.csv)}
            if a.name not in rows:
                raise CampaignError(f"--name {a.name}: no such row in {a.csv} (rows: {sorted(rows)})")
            row = rows[a.name]
            v = ship_check(row, shipped_accuracy(a.shipped, int(row["eval_images"]), int(row["eval_seed"]),
                                                 progress=not a.no_progress))
            for j, x in v["joints"].items():
                print(f"{j}: {x['candidate']:.2f} deg vs shipped {x['shipped']:.2f} deg "
                      f"({'better' if x['better'] else 'not better'})")
            print(f"{a.name}: " + ("better than the shipped model on every joint: re-tune the monitor "
                                   "(offline.bags.tune_monitor) and rerun the fault benchmark before shipping"
                                   if v["better_on_every_joint"] else "not better on every joint: not shipped"))
            raise SystemExit(0 if v["better_on_every_joint"] else 1)
        else:
            plot(a.csv, a.png)
    except CampaignError as e:
        raise SystemExit(f"error: {e}") from None


if __name__ == "__main__":
    main()
