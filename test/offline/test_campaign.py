"""offline.learn.campaign: one csv row per training run (held-out errors against cumulative training), a plot."""
import csv
import math

import numpy as np
import pytest

from offline.learn import campaign as cp

FIRST_LOG = [  # epoch, train_loss_mm, val_error_mm, lr, epoch_s, img_per_s, elapsed_min
    (1, 120.0, 95.0, 2e-3, 600.0, 150.0, 10.5),
    (2, 90.0, 80.0, 1e-3, 600.0, 160.0, 21.0),
    (3, 85.0, 82.0, 2e-5, 300.0, 155.0, 26.5),  # a budget-cut last epoch, validation a little worse
]
FOVEA_LOG = [(1, 2.0, 50.0, 1.1, 12.0, 1e-3, 900.0, 100.0, 15.0)]


def _write_log(path, rows, columns):
    """A log.csv as offline.learn.train / train_fovea write it (their own writer)."""
    from offline.learn.train import write_csv_row

    path.parent.mkdir(parents=True, exist_ok=True)
    for k, r in enumerate(rows):
        write_csv_row(path, dict(zip(columns, r, strict=True)), fresh=k == 0)


def fake_run(root, fovea=False, log=FIRST_LOG):
    _write_log(root / "log.csv", log,
               ("epoch", "train_loss_mm", "val_error_mm", "lr", "epoch_s", "img_per_s", "elapsed_min"))
    if fovea:
        _write_log(root / "fovea" / "log.csv", FOVEA_LOG, ("epoch", "train_loss", "val_error_mm", "val_pixel_px",
                                                          "val_depth_mm", "lr", "epoch_s", "img_per_s", "elapsed_min"))
    return root


@pytest.fixture(scope="module")
def recorded(tiny_model, tmp_path_factory):
    """One real record (4 fresh renders through the runtime path) through the command line."""
    tmp = tmp_path_factory.mktemp("campaign")
    run = fake_run(tmp / "runs" / "c1", fovea=True)
    csv_path, png = tmp / "reports" / "campaign.csv", tmp / "reports" / "campaign.png"
    cp.main(["record", "--model", str(tiny_model), "--run", str(run), "--name", "c1", "--commit", "abc1234",
             "--images", "4", "--distinct", "5000", "--csv", str(csv_path), "--png", str(png), "--no-progress"])
    return tmp, run, csv_path, png


def _rows(path):
    with path.open() as f:
        return list(csv.DictReader(f))


def test_record_writes_a_row_of_finite_fields_and_the_plot(recorded):
    _tmp, run, csv_path, png = recorded
    rows = _rows(csv_path)
    assert len(rows) == 1 and list(rows[0]) == cp.COLUMNS
    r = rows[0]
    assert (r["name"], r["commit"], r["run"], r["resume_of"]) == ("c1", "abc1234", str(run.resolve()), "")
    assert len(r["date"]) == 10 and r["date"][4] == "-" and (r["eval_images"], r["eval_seed"]) == ("4", "7000001")
    # 2 threads (TrainConfig's default: no train_info.json, no train_config in the tiny model's metadata)
    assert float(r["cpu_hours"]) == pytest.approx((26.5 + 15.0) / 60 * 2, rel=1e-5)
    assert float(r["train_hours"]) == pytest.approx((26.5 + 15.0) / 60, rel=1e-5)
    assert int(r["images_seen"]) == 90_000 + 96_000 + 46_500 and int(r["fovea_images_seen"]) == 90_000
    assert (r["epochs"], r["fovea_epochs"], r["distinct_images"], r["fovea_distinct_images"]) == ("3", "1", "5000",
                                                                                                  "0")
    assert (float(r["val_mm"]), float(r["val_mm_last"]), float(r["fovea_val_mm"])) == (80.0, 82.0, 50.0)
    for j in cp.JOINTS:
        for stat in ("mae", "median", "mae_tw", "median_tw"):
            v = float(r[f"{stat}_{j}"])
            assert math.isfinite(v) and 0 <= v <= 180
        assert float(r[f"mae_tw_{j}"]) <= float(r[f"mae_{j}"]) + 1e-6  # the twin is taken only when nearer
        for b in cp.T2_BINS.values():  # a cell no image falls into is empty
            assert r[f"t2_{j}_{b}"] == "" or 0 <= float(r[f"t2_{j}_{b}"]) <= 180
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"  # drawn from the one row


def test_recording_a_name_again_replaces_its_row(recorded, tiny_model, tmp_path):
    """The same model on the same held-out set gives the same errors; the row is replaced in its place."""
    _tmp, run, csv_path, png = recorded
    first = _rows(csv_path)[0]
    work = tmp_path / "campaign.csv"
    work.write_text(csv_path.read_text())
    other = fake_run(tmp_path / "c0")
    cp.record(tiny_model, other, "c0", images=2, csv_path=work, png=None, distinct=10, progress=False)
    row = cp.record(tiny_model, run, "c1", commit="def5678", images=4, csv_path=work, png=None, distinct=5000,
                    progress=False)
    rows = _rows(work)
    assert [r["name"] for r in rows] == ["c1", "c0"] and rows[0]["commit"] == "def5678"
    assert {k: v for k, v in rows[0].items() if k != "commit"} == {k: v for k, v in first.items() if k != "commit"}
    assert row["mae_j1"] == pytest.approx(float(first["mae_j1"]), rel=1e-5)


@pytest.fixture
def no_eval(monkeypatch):
    """The held-out errors made up (the csv bookkeeping under test, not the evaluation)."""
    errors = {**{f"{s}_{j}": 1.0 for s in ("mae", "median", "mae_tw", "median_tw") for j in cp.JOINTS},
              **{f"t2_{j}_{b}": None for j in cp.JOINTS for b in cp.T2_BINS.values()}}
    monkeypatch.setattr(cp, "accuracy", lambda *a, **k: errors)


def test_resume_of_accumulates_training_and_counts_shared_data_once(no_eval, tiny_model, tmp_path):
    csv_path = tmp_path / "c.csv"
    a = cp.record(tiny_model, fake_run(tmp_path / "a", fovea=True), "a", csv_path=csv_path, png=None, distinct=100,
                  progress=False)
    b = cp.record(tiny_model, fake_run(tmp_path / "b"), "b", csv_path=csv_path, png=None, distinct=50,
                  resume_of="a", progress=False)
    assert b["cpu_hours"] == pytest.approx(a["cpu_hours"] + 26.5 / 60 * 2, rel=1e-5)  # the csv keeps 6 digits
    assert b["images_seen"] == 2 * a["images_seen"] and b["fovea_images_seen"] == a["fovea_images_seen"]
    assert b["run_images_seen"] == a["images_seen"] and b["distinct_images"] == 150
    # the same folder trained on (train --resume: its log goes on): the earlier share is not counted twice
    longer = [*FIRST_LOG, (4, 80.0, 78.0, 1e-5, 600.0, 150.0, 37.0)]
    c = cp.record(tiny_model, fake_run(tmp_path / "b", log=longer), "c", csv_path=csv_path, png=None, distinct=50,
                  resume_of="b", progress=False)
    assert c["images_seen"] == a["images_seen"] + b["run_images_seen"] + 90_000
    assert c["cpu_hours"] == pytest.approx(a["cpu_hours"] + 37.0 / 60 * 2, rel=1e-5)
    with pytest.raises(cp.CampaignError, match="no such row"):
        cp.record(tiny_model, tmp_path / "b", "d", csv_path=csv_path, png=None, resume_of="zz", progress=False)
    cp.plot(csv_path, tmp_path / "c.png")
    assert (tmp_path / "c.png").stat().st_size > 1000


def test_a_fovea_only_run_adds_its_fovea_and_counts_the_unchanged_first_stage_once(no_eval, tiny_model, tmp_path):
    csv_path = tmp_path / "c.csv"
    first = fake_run(tmp_path / "c3")
    b = cp.record(tiny_model, first, "c3", csv_path=csv_path, png=None, distinct=50, progress=False)
    fov = tmp_path / "f1"
    _write_log(fov / "log.csv", FOVEA_LOG, ("epoch", "train_loss", "val_error_mm", "val_pixel_px", "val_depth_mm",
                                           "lr", "epoch_s", "img_per_s", "elapsed_min"))
    f = cp.record(tiny_model, first, "c4", csv_path=csv_path, png=None, distinct=50, resume_of="c3",
                  progress=False, fovea_run=fov, cpu_hours=b["cpu_hours"] + 0.5)
    assert f["images_seen"] == b["images_seen"] and f["fovea_images_seen"] == 90_000
    assert f["cpu_hours"] == pytest.approx(b["cpu_hours"] + 0.5, rel=1e-5)
    assert float(f["fovea_val_mm"]) == 50.0
    with pytest.raises(cp.CampaignError, match="no log.csv"):
        cp.record(tiny_model, first, "c5", csv_path=csv_path, png=None, distinct=50, resume_of="c4",
                  progress=False, fovea_run=tmp_path / "nowhere")


def test_distinct_images_are_keyed_by_the_data_so_reruns_on_it_count_once():
    cfg = {"render": {"width": 128}}
    d1 = cp.datasets_of({"dataset": "/nowhere", "images": 1000, "seed": 101, "datagen_config": cfg}, None, "x")
    d2 = cp.datasets_of({"images": 1500, "seed": 101, "datagen_config": cfg}, None, "y")  # the same data, extended
    d3 = cp.datasets_of({"images": 700, "seed": 102, "datagen_config": cfg}, None, "z")
    assert list(d1) == list(d2) != list(d3)
    assert sum(cp._union(cp._union(d1, d2), d3).values()) == 2200
    assert cp.datasets_of({}, None, "x") == {} and cp.datasets_of({}, 42, "x") == {"given-x": 42}


def test_a_model_whose_metadata_names_no_data_needs_distinct(no_eval, tiny_model, tmp_path):
    with pytest.raises(cp.CampaignError, match="--distinct"):
        cp.record(tiny_model, fake_run(tmp_path / "r"), "r", csv_path=tmp_path / "c.csv", png=None, progress=False)
    with pytest.raises(cp.CampaignError, match="log.csv not found"):
        cp.record(tiny_model, tmp_path / "empty", "r", csv_path=tmp_path / "c.csv", png=None, distinct=1,
                  progress=False)


def test_a_csv_with_other_columns_is_refused(no_eval, tiny_model, tmp_path, capsys):
    bad = tmp_path / "old.csv"
    bad.write_text("name,date,cpu_hours,mae_j1\nold,2026-12-01,1.0,3.0\n")
    before = bad.read_text()
    with pytest.raises(SystemExit, match="other columns than this tool writes.*missing.*unknown"):
        cp.main(["record", "--model", str(tiny_model), "--run", str(fake_run(tmp_path / "r")), "--name", "x",
                 "--distinct", "1", "--csv", str(bad), "--png", str(tmp_path / "p.png")])
    assert bad.read_text() == before
    with pytest.raises(SystemExit, match="other columns"):
        cp.main(["plot", "--csv", str(bad), "--png", str(tmp_path / "p.png")])
    reordered = tmp_path / "reordered.csv"
    reordered.write_text(",".join(reversed(cp.COLUMNS)) + "\n")
    with pytest.raises(cp.CampaignError, match="another order"):
        cp.read_rows(reordered)


def test_values_are_written_plainly():
    assert cp._cell(None) == "" and cp._cell(float("nan")) == "" and cp._cell(np.float64(1.23456789)) == "1.23457"
    assert cp._cell(12) == "12" and cp._cell("abc") == "abc"


def test_ship_check_needs_every_joint_better_and_the_shipped_errors_are_measured_once(tmp_path, monkeypatch):
    shipped = {f"mae_tw_j{j}": 10.0 for j in range(1, 7)}
    row = {"name": "c9", **{f"mae_tw_j{j}": 9.0 for j in range(1, 7)}}
    assert cp.ship_check(row, shipped)["better_on_every_joint"]
    row["mae_tw_j6"] = 10.0  # equal is not better
    v = cp.ship_check(row, shipped)
    assert not v["better_on_every_joint"] and [j for j, x in v["joints"].items() if not x["better"]] == ["j6"]
    calls = []
    monkeypatch.setattr(cp, "accuracy", lambda *a, **k: calls.append(a) or shipped)
    model = tmp_path / "m.onnx"
    model.write_bytes(b"one model")
    cache = tmp_path / "shipped.json"
    assert cp.shipped_accuracy(model, 4, cache=cache) == shipped
    assert cp.shipped_accuracy(model, 4, cache=cache) == shipped and len(calls) == 1  # cached
    model.write_bytes(b"another model")  # a new shipped model is measured again
    cp.shipped_accuracy(model, 4, cache=cache)
    assert len(calls) == 2
