"""Scenario YAML -> rosbag2 bag (offline.bags.scenario): validation, trajectories, encoder faults, the bag layout
(mcap and sqlite3, read with rosbags, the mcap library and sqlite3), rendering with an occluder."""
import json
import math
import sqlite3
from pathlib import Path

import numpy as np
import pytest
import yaml

from armpose_ros.replay import Bag, bag_info, header_stamp_ns, typestore
from offline.bags.scenario import (
    JOINTS,
    ScenarioError,
    build_bag,
    encoder_stream,
    load_scenario,
    main,
    make_motion,
)

ROOT = Path(__file__).resolve().parents[2]
T0 = 1767225600.0


@pytest.fixture(scope="module")
def checker():
    from offline.sim.poses import PoseChecker
    return PoseChecker("gripper")


BAD = {
    "no_duration": ({}, "duration: required"),
    "unknown_key": ({"duration": 1, "durration": 2}, "unknown key(s) ['durration']"),
    "negative_rate": ({"duration": 1, "rates": {"image": -30}}, "rates.image: must be > 0"),
    "bad_storage": ({"duration": 1, "storage": "rosbag1"}, "storage: mcap or sqlite3"),
    "zstd_sqlite": ({"duration": 1, "storage": "sqlite3", "compression": "zstd"}, "zstd needs storage: mcap"),
    "fault_kind": ({"duration": 1, "faults": [{"kind": "bias", "joint": 1, "start": 0, "end": 1}]},
                   "faults[0].kind: one of offset, drift, stuck, noise, dropout"),
    "fault_joint": ({"duration": 1, "faults": [{"kind": "offset", "joint": 7, "start": 0, "end": 1, "size": 5}]},
                    "faults[0].joint: expected 1..6"),
    "fault_times": ({"duration": 5, "faults": [{"kind": "stuck", "joint": 1, "start": 3, "end": 2}]},
                    "faults[0].end (2.0) must be after start (3.0)"),
    "fault_after_end": ({"duration": 5, "faults": [{"kind": "stuck", "joint": 1, "start": 6, "end": 7}]},
                        "is not before the end of the scenario"),
    "fault_size": ({"duration": 5, "faults": [{"kind": "offset", "joint": 1, "start": 1, "end": 2}]},
                   "faults[0].size: required for offset (deg)"),
    "dropout_all_only_for_dropout": ({"duration": 5, "faults": [{"kind": "offset", "joint": "all", "start": 1,
                                                                  "end": 2, "size": 3}]}, "faults[0].joint"),
    "occlusion_target": ({"duration": 5, "occlusions": [{"start": 1, "end": 2, "target": "elbow"}]},
                         "occlusions[0].target: one of wrist"),
    "trajectory_kind": ({"duration": 5, "trajectory": {"kind": "circle"}}, "trajectory.kind: one of smooth"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_invalid_scenarios_are_refused_naming_the_key(case):
    d, text = BAD[case]
    with pytest.raises(ScenarioError) as e:
        load_scenario(d)
    assert text in str(e.value)


def test_a_yaml_file_error_names_the_file(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text(yaml.safe_dump({"duration": 2, "faults": [{"kind": "offset", "joint": 2, "start": 0, "end": 1}]}))
    with pytest.raises(ScenarioError, match=r"bad\.yaml: faults\[0\]\.size"):
        load_scenario(p)
    with pytest.raises(FileNotFoundError):
        load_scenario(tmp_path / "nope.yaml")


def test_bundled_scenarios_load_and_their_motion_is_valid_and_smooth(checker):
    files = sorted((ROOT / "config" / "scenarios").glob("*.yaml"))
    names = {f.stem for f in files}
    assert {"demo", "test_healthy", "test_offset_j2", "test_stuck_j1", "test_dropout", "test_occlusion"} <= names
    for f in files:
        sc = load_scenario(f)
        m = make_motion(sc, checker)
        assert m.t[0] == 0.0 and m.t[-1] >= sc.duration - 1e-6, f.name
        assert checker.valid(m.q[::10]).all(), f.name
        step = np.degrees(np.abs(np.diff(m.q, axis=0))).max()
        assert step < 1.0, f"{f.name}: {step:.2f} deg in one 1/300 s step"  # < 300 deg/s: no jumps
    demo = load_scenario("demo")
    assert {f.kind for f in demo.faults} == {"offset", "drift", "stuck", "noise", "dropout"}
    assert demo.occlusions and demo.duration <= 45


def test_trajectory_kinds(checker):
    sweep = make_motion(load_scenario({"duration": 6, "trajectory": {"kind": "sweep", "joints": [3],
                                                                     "amplitude_deg": 20}}), checker)
    moved = np.degrees(np.ptp(sweep.q, axis=0))
    assert moved[2] == pytest.approx(40.0, abs=0.5) and np.all(moved[[0, 1, 3, 4, 5]] < 1e-9)
    pp = make_motion(load_scenario({"duration": 20, "trajectory": {"kind": "pick_and_place", "pause_s": 1.0}}),
                     checker)
    v = np.abs(np.diff(pp.q, axis=0)).max(axis=1)
    still = np.flatnonzero(v == 0)
    runs = np.split(still, np.flatnonzero(np.diff(still) > 1) + 1)
    assert max(len(r) for r in runs) >= 299  # the 1 s pauses at pick and place
    assert np.degrees(np.ptp(pp.q[:, 0])) > 80  # travels between the stations
    bad = {"kind": "via_points", "via": [[0, -90, 90, 0, 0, 0], [0, 60, 0, 0, 0, 0]]}
    with pytest.raises(ScenarioError, match="not valid"):
        make_motion(load_scenario({"duration": 2, "trajectory": bad}), checker)
    a = make_motion(load_scenario({"duration": 4, "seed": 3}), checker)
    b = make_motion(load_scenario({"duration": 4, "seed": 3}), checker)
    np.testing.assert_array_equal(a.q, b.q)  # reproducible from the seed


def test_encoder_faults_follow_their_definition(checker):
    sc = load_scenario({"duration": 4.0, "trajectory": {"kind": "sweep", "joints": [3], "pause": 0.0},
                        "faults": [{"kind": "offset", "joint": 1, "start": 0.5, "end": 1.5, "size": 10},
                                   {"kind": "drift", "joint": 2, "start": 1.0, "end": 3.0, "size": 4},
                                   {"kind": "stuck", "joint": 3, "start": 1.0, "end": 2.0},
                                   {"kind": "noise", "joint": 4, "start": 0.0, "end": 4.0, "size": 5},
                                   {"kind": "dropout", "joint": 5, "start": 2.0, "end": 2.5},
                                   {"kind": "dropout", "start": 3.0, "end": 3.2}]})
    e = encoder_stream(sc, make_motion(sc, checker))
    t, d = e.t, np.degrees(e.q - e.truth)
    assert len(t) == 401 and t[1] - t[0] == pytest.approx(0.01)
    on = (t >= 0.5) & (t < 1.5)
    np.testing.assert_allclose(d[on, 0], 10.0, atol=1e-9)
    assert np.all(d[~on, 0] == 0)
    dr = (t >= 1.0) & (t < 3.0)
    np.testing.assert_allclose(d[dr, 1], 4.0 * (t[dr] - 1.0), atol=1e-9)
    st = (t >= 1.0) & (t < 2.0)
    assert np.all(e.q[st, 2] == e.q[np.flatnonzero(st)[0], 2])
    assert np.degrees(np.ptp(e.truth[st, 2])) > 1.0  # the joint moved while the encoder stuck
    assert np.std(d[:, 3]) == pytest.approx(5.0, rel=0.2)
    assert not e.present[(t >= 2.0) & (t < 2.5), 4].any() and e.present[t < 2.0, 4].all()
    assert not e.sent[(t >= 3.0) & (t < 3.2)].any() and e.sent[t < 3.0].all()


def _blank(**kw):
    d = {"name": "blank", "duration": 1.0, "images": "blank", "rates": {"image": 10.0},
         "faults": [{"kind": "offset", "joint": 2, "start": 0.3, "end": 0.8, "size": 10}],
         "occlusions": [{"start": 0.5, "end": 0.9}]}
    d.update(kw)
    return load_scenario(d)


@pytest.mark.parametrize("storage", ["mcap", "sqlite3"])
def test_bag_layout_topics_stamps_and_ground_truth(tmp_path, storage):
    sc = _blank(storage=storage)
    gt = build_bag(sc, tmp_path / "bag", progress=False)
    bag = tmp_path / "bag"
    meta = yaml.safe_load((bag / "metadata.yaml").read_text())["rosbag2_bagfile_information"]
    assert meta["version"] == 9 and meta["storage_identifier"] == storage
    counts = {t["topic_metadata"]["name"]: t["message_count"] for t in meta["topics_with_message_count"]}
    assert counts == {"/camera/image_raw": 11, "/joint_states": 101, "/ground_truth/joint_states": 101,
                      "/ground_truth/faults": 1}
    ext = "mcap" if storage == "mcap" else "db3"
    assert [p.name for p in bag.iterdir() if p.suffix in (".mcap", ".db3")] == [f"bag.{ext}"]
    info = bag_info(bag)
    assert info.topics["/camera/image_raw"].msgtype == "sensor_msgs/msg/Image"
    assert info.topics["/joint_states"].header_first and not info.topics["/ground_truth/faults"].header_first
    ts = typestore()
    msgs = list(Bag(bag).messages())
    assert [m.t_ns for m in msgs] == sorted(m.t_ns for m in msgs)
    imgs = [ts.deserialize_cdr(m.data, m.msgtype) for m in msgs if m.topic == "/camera/image_raw"]
    img_t = [m.t_ns for m in msgs if m.topic == "/camera/image_raw"]
    for k, (im, tb) in enumerate(zip(imgs, img_t, strict=True)):
        assert (im.width, im.height, im.encoding, im.step, im.header.frame_id) == (640, 480, "rgb8", 1920,
                                                                                   "camera_optical_frame")
        stamp = im.header.stamp.sec * 10**9 + im.header.stamp.nanosec
        assert stamp == int(T0 * 1e9) + k * 100_000_000 and tb == stamp + 30_000_000  # 30 ms camera latency
    js = [(m, ts.deserialize_cdr(m.data, m.msgtype)) for m in msgs if m.topic == "/joint_states"]
    truth = {header_stamp_ns(m.data): ts.deserialize_cdr(m.data, m.msgtype) for m in msgs
             if m.topic == "/ground_truth/joint_states"}
    for m, j in js:
        s = header_stamp_ns(m.data)
        assert list(j.name) == JOINTS and s in truth
        dt = (s - int(T0 * 1e9)) * 1e-9
        off = 10.0 if 0.3 - 1e-9 <= dt < 0.8 - 1e-9 else 0.0
        assert math.degrees(j.position[1] - truth[s].position[1]) == pytest.approx(off, abs=1e-9)
    text = next(ts.deserialize_cdr(m.data, m.msgtype).data for m in msgs if m.topic == "/ground_truth/faults")
    on_topic, in_file = json.loads(text), json.loads((bag / "faults.json").read_text())
    assert on_topic["faults"] == in_file["faults"] == gt["faults"]
    f = in_file["faults"][0]
    assert (f["kind"], f["joint"], f["joint_name"], f["start"], f["end"], f["size"], f["unit"]) == \
        ("offset", 2, "joint_a2", 0.3, 0.8, 10.0, "deg")
    assert f["start_stamp"] == pytest.approx(T0 + 0.3)
    assert in_file["occlusions"][0]["joints"] == [5, 6] and in_file["start_time"] == T0
    if storage == "sqlite3":
        con = sqlite3.connect(bag / "bag.db3")
        n = con.execute("SELECT count(*) FROM messages").fetchone()[0]
        topics = {r[0] for r in con.execute("SELECT name FROM topics")}
        con.close()
        assert n == 214 and "/camera/image_raw" in topics


@pytest.mark.parametrize("compression", ["none", "zstd"])
def test_mcap_bag_opens_with_the_mcap_library(tmp_path, compression):
    from mcap.reader import make_reader

    build_bag(_blank(compression=compression), tmp_path / "bag", progress=False)
    with open(tmp_path / "bag" / "bag.mcap", "rb") as fh:
        r = make_reader(fh)
        summary = r.get_summary()
        chans = {c.topic: c for c in summary.channels.values()}
        assert chans["/camera/image_raw"].message_encoding == "cdr"
        assert summary.schemas[chans["/camera/image_raw"].schema_id].name == "sensor_msgs/msg/Image"
        assert summary.statistics.channel_message_counts[chans["/joint_states"].id] == 101
        if compression == "zstd":
            assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
        n = sum(1 for _ in r.iter_messages(topics=["/camera/image_raw"]))
    assert n == 11


def test_cli_writes_a_bag_and_refuses_to_overwrite(tmp_path, capsys):
    out = tmp_path / "cli_bag"
    args = ["test_healthy", "--out", str(out), "--set", "images=blank", "--set", "duration=0.5",
            "--set", "rates.image=5", "--no-progress"]
    assert main(args) == 0
    assert (out / "metadata.yaml").is_file() and (out / "faults.json").is_file()
    assert not list(tmp_path.glob(".*partial*"))
    assert main(args) == 2
    assert "exists" in capsys.readouterr().err
    assert main(["demo", "--out", str(tmp_path / "x"), "--set", "storage=floppy"]) == 2


def test_rendered_frames_keep_the_scene_and_the_occluder_hides_the_wrist(tmp_path):
    sc = load_scenario({"name": "render", "duration": 0.6, "rates": {"image": 5.0}, "seed": 11,
                        "trajectory": {"kind": "sweep", "joints": [1], "amplitude_deg": 10},
                        "occlusions": [{"start": 0.4, "end": 0.6, "target": "wrist"}]})
    gt = build_bag(sc, tmp_path / "bag", progress=False)
    ts = typestore()
    frames = [np.asarray(ts.deserialize_cdr(m.data, m.msgtype).data).reshape(480, 640, 3)
              for m in Bag(tmp_path / "bag").messages(["/camera/image_raw"])]
    assert len(frames) == 4 and all(f.std() > 10 for f in frames)
    # one scene for the whole bag: the top rows (background, far from the arm) stay the same up to noise
    import cv2
    top = [cv2.GaussianBlur(f[:60], (0, 0), 3).astype(float) for f in frames]
    assert np.abs(top[0] - top[1]).mean() < 3
    vis = gt["occlusions"][0]["visibility"]
    assert vis["links"] == ["link_5", "link_6"]
    assert max(vis["during"]) < 0.5 * max(vis["before"])
