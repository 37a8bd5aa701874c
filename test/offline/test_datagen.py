"""Dataset generation: config validation, shards + manifest, reproducibility, targets, poses."""
import json

import numpy as np
import pytest

from armpose_ros.camera import CameraModel, look_at

SMALL = {"render": {"shard_size": 2}}


# --- configuration ------------------------------------------------------------------------
@pytest.mark.parametrize("override, message", [
    ({"textures": {"kinds": ["noise", "marble"]}}, "unknown texture kind 'marble'"),
    ({"distractors": {"size": [-0.1, 0.2]}}, "distractors.size: negative value -0.1 is not allowed"),
    ({"distractors": {"occluder_size": [0.0, 0.1]}}, "distractors.occluder_size: must be > 0"),
    ({"lights": {"count": [3, 1]}}, "lights.count: low 3 is greater than high 1"),
    ({"lights": {"count": [1, 6]}}, "lights.count: high 6 is above the maximum 4"),
    ({"render": {"width": 0}}, "render.width: must be > 0"),
    ({"render": {"height": -5}}, "render.height: negative value -5 is not allowed"),
    ({"camera_jitter": {"translation": -0.01}}, "camera_jitter.translation: negative value"),
    ({"blur": {"prob": 1.5}}, "blur.prob: a probability must be in [0, 1]"),
    ({"distractors": {"shapes": ["box", "torus"]}}, "unknown shape 'torus'"),
    ({"lights": {"colour": 1}}, "datagen.lights: unknown key(s) ['colour']"),
    ({"room": {"wall_distance": "far"}}, "room.wall_distance: expected a [low, high] pair"),
    ({"room": {"wall_distance": [0.5, 2.0]}}, "room.wall_distance: low 0.5 is below the minimum 1.25"),
    ({"render": {"tool": "hammer"}}, "render.tool: unknown tool 'hammer'"),
    ({"render": {"crop": "centre"}}, "render.crop: must be 'workspace' or 'full'"),
    ({"lights": {"shadow_size": 8}}, "lights.shadow_size: an integer of at least 16 texels, got 8"),
])
def test_bad_config_is_rejected_with_a_clear_message(override, message):
    from offline.sim.randomization import ConfigError, load_config

    with pytest.raises(ConfigError) as e:
        load_config(None, override)
    assert message in str(e.value)


def test_shipped_config_equals_the_defaults():
    from armpose_ros.paths import data_file
    from offline.sim.randomization import DatagenConfig, load_config

    assert load_config(data_file("config", "datagen.yaml")).to_dict() == DatagenConfig().to_dict()


def test_camera_that_sees_no_robot_fails_before_rendering(tmp_path):
    from armpose_ros.paths import data_file
    from offline.sim.datagen import generate
    from offline.sim.randomization import ConfigError

    cam = CameraModel.from_yaml(data_file("config", "camera.yaml"))
    away = cam.with_pose(look_at([2.0, 1.0, 1.0], [6.0, 3.0, 1.0]))  # looks away from the robot
    with pytest.raises(ConfigError, match="sees no part of the robot"):
        generate(tmp_path / "d", 3, config=None, overrides=SMALL, camera=away, progress=False)
    assert not (tmp_path / "d").exists()
    with pytest.raises(ConfigError, match="unknown texture kind"):
        generate(tmp_path / "d", 3, overrides={"textures": {"kinds": ["wood"]}}, progress=False)
    with pytest.raises(ConfigError, match="count must be a positive integer"):
        generate(tmp_path / "d", 0, progress=False)
    assert not (tmp_path / "d").exists()


def test_every_randomization_can_be_switched_off():
    """All sections disabled: nominal camera, plain room, no distractors, clean image."""
    from offline.sim.datagen import SampleGenerator, prepare
    from offline.sim.randomization import load_config

    off = {k: {"enabled": False} for k in ("camera_jitter", "distractors", "robot_color", "scene_color",
                                            "textures", "room", "lights", "noise", "blur")}
    off["render"] = {"width": 64, "height": 64}
    setup = prepare(load_config(None, off))
    gen = SampleGenerator(setup, seed=0)
    try:
        a, b = gen.make(0), gen.make(1)
    finally:
        gen.close()
    assert gen.renderer.n_materials == 0
    for it in (a, b):
        assert it["n_distractors"] == 0 and not (it["mask"] == 8).any() and (it["mask"] > 0).any()
        np.testing.assert_allclose(it["K"], setup.render_camera.K)
        np.testing.assert_allclose(it["T_base_camera"], setup.camera.T_base_camera)
    assert not np.allclose(a["q"], b["q"])


def test_cli_reports_bad_config(capsys, tmp_path):
    from offline.sim.datagen import main

    assert main(["--out", str(tmp_path / "x"), "--count", "2", "--set", "render.width=-1", "--no-progress"]) == 2
    assert "render.width: negative value -1 is not allowed" in capsys.readouterr().err


# --- generation ---------------------------------------------------------------------------
@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    from offline.sim.datagen import generate

    out = tmp_path_factory.mktemp("synth") / "train"
    manifest = generate(out, 5, seed=3, workers=1, overrides=SMALL, progress=False)
    return out, manifest


def test_shards_and_manifest(dataset):
    from offline.sim.dataset import SyntheticDataset

    out, manifest = dataset
    assert sorted(p.name for p in out.glob("*.npz")) == ["shard_00000.npz", "shard_00001.npz", "shard_00002.npz"]
    m = json.loads((out / "manifest.json").read_text())
    assert m["count"] == 5 and m["seed"] == 3 and [s["count"] for s in m["shards"]] == [2, 2, 1]
    assert m["image"] == {"width": 128, "height": 128} and len(m["crop"]) == 4
    assert m["config"]["textures"]["kinds"] == ["noise", "checker", "gradient", "stripes"]
    assert "git_commit" in m["code_version"] and m["mask_names"][8] == "distractor"
    ds = SyntheticDataset(out)
    assert len(ds) == 5
    it = ds[4]
    assert it["image"].shape == (128, 128, 3) and it["image"].dtype == np.uint8
    assert it["mask"].shape == (128, 128) and it["index"] == 4
    lab = ds.labels()
    assert lab["q"].shape == (5, 6) and lab["visibility"].shape == (5, 7) and lab["K"].shape == (5, 3, 3)
    np.testing.assert_array_equal(lab["index"], np.arange(5))
    from offline.sim.robot_mesh import kr6

    model = kr6("gripper")[0].model
    assert model.in_limits(lab["q"]).all()
    assert ((lab["visibility"] >= 0) & (lab["visibility"] <= 1)).all()
    # bottom rows of the crop lie outside the 640x480 image: black and background, as at runtime
    outside = np.array(m["crop"])[1] + (np.arange(128) + 0.5) * m["crop"][3] / 128 >= 480
    assert outside.any() and (it["image"][outside] == 0).all() and (it["mask"][outside] == 0).all()


def test_same_seed_same_dataset_whatever_the_workers(dataset, tmp_path):
    """Image i depends only on (config, seed, i): two processes and another shard size give
    the same arrays as the in-process run."""
    from offline.sim.datagen import generate
    from offline.sim.dataset import SyntheticDataset

    out, _ = dataset
    generate(tmp_path / "b", 4, seed=3, workers=2, overrides={"render": {"shard_size": 3}}, progress=False)
    a, b = SyntheticDataset(out), SyntheticDataset(tmp_path / "b")
    for i in range(4):
        for k in ("image", "mask", "q", "visibility", "K", "T_base_camera"):
            np.testing.assert_array_equal(a[i][k], b[i][k])
    with pytest.raises(FileExistsError):
        generate(tmp_path / "b", 4, seed=3, progress=False)


def test_resume_extends_a_dataset_keeping_its_shards(dataset, tmp_path):
    """A complete dataset grown to more images keeps its shards untouched and equals a fresh one."""
    import shutil

    from offline.sim.datagen import generate
    from offline.sim.dataset import SyntheticDataset

    src, _ = dataset  # 5 images, seed 3, shards of 2: two full shards and one of 1, which is re-rendered
    grown = tmp_path / "grown"
    shutil.copytree(src, grown)
    before = {p.name: p.stat().st_mtime_ns for p in sorted(grown.glob("shard_*.npz"))[:2]}
    m = generate(grown, 8, seed=3, workers=1, overrides=SMALL, progress=False, resume=True)
    assert m["count"] == 8 and len(m["shards"]) == 4
    assert {p.name: p.stat().st_mtime_ns for p in grown.glob("shard_*.npz") if p.name in before} == before
    assert len(before) == 2
    g0 = json.loads((src / "manifest.json").read_text())["generation"]
    assert m["generation"]["reused_images"] == 4  # and the time counts them at their first rate
    assert m["generation"]["seconds"] > g0["seconds"] * 4 / 5
    fresh = generate(tmp_path / "fresh", 8, seed=3, workers=1, overrides=SMALL, progress=False)
    a, b = SyntheticDataset(grown), SyntheticDataset(tmp_path / "fresh")
    for i in (0, 5, 6, 7):
        for k in ("image", "q", "K"):
            np.testing.assert_array_equal(a[i][k], b[i][k])
    assert fresh["count"] == 8
    # another seed is still refused
    with pytest.raises(FileExistsError):
        generate(grown, 8, seed=4, overrides=SMALL, progress=False, resume=True)


def test_a_dataset_written_before_a_config_section_existed_is_still_recognized(dataset, tmp_path):
    """A manifest without the ``fovea`` section (older code) is the same config with the section's defaults."""
    import shutil

    from offline.sim.datagen import generate

    src, _ = dataset
    old = tmp_path / "old"
    shutil.copytree(src, old)
    m = json.loads((old / "manifest.json").read_text())
    del m["config"]["fovea"]
    (old / "manifest.json").write_text(json.dumps(m))
    stamps = {p.name: p.stat().st_mtime_ns for p in old.glob("shard_*.npz")}
    again = generate(old, m["count"], seed=m["seed"], workers=1, overrides=SMALL, progress=False, resume=True)
    assert again["count"] == m["count"] and {p.name: p.stat().st_mtime_ns for p in old.glob("shard_*.npz")} == stamps
    # but a section that changes the images does not match
    m["config"]["fovea"] = {"enabled": True}
    (old / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(FileExistsError):
        generate(old, m["count"], seed=m["seed"], workers=1, overrides=SMALL, progress=False, resume=True)


def test_contact_sheet_from_dataset(dataset, tmp_path):
    from offline.sim.contact_sheet import main

    out, _ = dataset
    assert main(["--data", str(out), "--out", str(tmp_path / "sheet.png"), "--count", "4"]) == 0
    import cv2

    img = cv2.imread(str(tmp_path / "sheet.png"))
    assert img is not None and img.shape[0] > 256 and img.shape[1] > 4 * 256


# --- targets --------------------------------------------------------------------------------
def test_targets_from_joint_angles(dataset, rng):
    from armpose_ros.viewpoints import default_viewpoints, stack_T_V, to_viewpoints
    from offline.sim.dataset import SyntheticDataset, targets
    from offline.sim.robot_mesh import kr6

    desc, _tool, cloud = kr6("gripper")
    q = SyntheticDataset(dataset[0]).labels()["q"]
    idx = np.sort(rng.choice(len(cloud.P_initial), 50, replace=False))
    t = targets(q, idx, "gripper")
    assert t.shape == (5, 4, 50, 3)
    ref = to_viewpoints(desc.model.pose_points(q, cloud.P_initial[idx], cloud.labels[idx]),
                        stack_T_V(default_viewpoints(4)))
    np.testing.assert_allclose(t, ref, atol=1e-12)
    # a subset of keypoints is the same subset of the targets: keypoints can be chosen later
    np.testing.assert_allclose(targets(q[:2], idx[::5], "gripper"), t[:2, :, ::5], atol=1e-12)
    assert targets(q[0], idx).shape == (4, 50, 3)
    with pytest.raises(IndexError):
        targets(q, [len(cloud.P_initial)])


# --- poses ----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def checker():
    from offline.sim.poses import PoseChecker

    return PoseChecker("gripper")


def test_pose_sampling_rejects_collisions(checker, rng):
    q = checker.sample(200, rng)
    assert checker.model.in_limits(q).all() and checker.valid(q).all()
    assert not checker.self_collision(q).any() and not checker.floor_penetration(q).any()
    folded = np.radians([0, 0, 150, 0, 0, 0])  # forearm folded onto the upper arm and base
    assert checker.self_collision(folded)[0] and not checker.valid(folded)[0]
    into_floor = np.radians([0, 30, 100, 0, 0, 0])  # reaching down through the floor
    assert checker.floor_penetration(into_floor)[0] and not checker.valid(into_floor)[0]
    assert checker.valid(np.zeros(6))[0]
    # uniform samples hit both failure kinds often enough for the checks to matter
    u = checker.model.random_poses(400, rng)
    assert 0.05 < checker.self_collision(u).mean() < 0.5 and 0.05 < checker.floor_penetration(u).mean() < 0.5
    for qi in q[:5]:
        np.testing.assert_allclose(checker.link_frames(qi), checker.model.link_frames(qi), atol=1e-12)


def test_smooth_trajectory(checker, rng):
    from offline.sim.poses import smooth_trajectory

    tr = smooth_trajectory(checker, rng, duration=6.0, rate=30.0, speed_fraction=0.3)
    assert tr.q.shape == (len(tr.t), 6) and tr.t[-1] <= 6.0 + 1e-9 and len(tr.t) >= 170
    np.testing.assert_allclose(np.diff(tr.t), 1 / 30, atol=1e-9)
    assert checker.valid(tr.q).all()
    vmax = np.array([j.velocity for j in checker.model.revolute])
    assert (np.abs(tr.qd) <= 0.3 * vmax + 1e-9).all()
    fd = np.diff(tr.q, axis=0) * 30
    assert np.abs(fd - 0.5 * (tr.qd[1:] + tr.qd[:-1])).max() < 0.05  # qd is the derivative of q
    acc = np.diff(tr.qd, axis=0) * 30
    assert np.abs(acc).max() < 20.0  # no jumps in velocity


def test_supersampled_images_keep_the_configured_size():
    """render.supersample = 2 renders at 2x and stores images, masks and intrinsics at the configured size."""
    from armpose_ros.paths import data_file
    from offline.sim.datagen import SampleGenerator, prepare
    from offline.sim.randomization import load_config

    out = {}
    for ss in (1, 2):
        cfg = load_config(data_file("config", "datagen.yaml"), {"render": {"supersample": ss, "width": 64,
                                                                            "height": 64}})
        g = SampleGenerator(prepare(cfg), 5)
        try:
            out[ss] = g.make(3)
        finally:
            g.close()
    a, b = out[1], out[2]
    assert b["image"].shape == (64, 64, 3) and b["mask"].shape == (64, 64)
    np.testing.assert_allclose(a["K"], b["K"])
    np.testing.assert_allclose(a["q"], b["q"])
    # same scene: the robot covers about the same pixels
    ra, rb = (a["mask"] >= 1) & (a["mask"] <= 7), (b["mask"] >= 1) & (b["mask"] <= 7)
    assert (ra & rb).sum() / max(1, (ra | rb).sum()) > 0.7


def test_cast_shadows_change_the_image_not_the_scene():
    """lights.shadow_prob = 1 renders the same pose and scene with shadows; lights.shadow_size reaches MuJoCo."""
    from armpose_ros.paths import data_file
    from offline.sim.datagen import SampleGenerator, prepare
    from offline.sim.randomization import load_config

    out = {}
    for prob, size in ((0.0, 1024), (1.0, 256)):
        cfg = load_config(data_file("config", "datagen.yaml"), {"render": {"width": 64, "height": 64},
                                                                 "lights": {"shadow_prob": prob, "shadow_size": size}})
        g = SampleGenerator(prepare(cfg), 5)
        try:
            assert g.renderer.model.vis.quality.shadowsize == size
            out[prob] = [g.make(i) for i in range(3)]
        finally:
            g.close()
    for a, b in zip(out[0.0], out[1.0], strict=True):
        assert np.allclose(a["q"], b["q"]) and np.allclose(a["visibility"], b["visibility"])
    # shadows only darken: some images change, none gets brighter on average
    diff = [b["image"].astype(float).mean() - a["image"].astype(float).mean()
            for a, b in zip(out[0.0], out[1.0], strict=True)]
    assert max(diff) <= 0.0 and min(diff) < -0.2, diff
