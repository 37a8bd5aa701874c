"""Vertex reduction (offline.sim.reduction, paper section IV) and the committed keypoint selections."""
import json

import numpy as np
import pytest

from armpose_ros.fitting import PoseFitter
from armpose_ros.paths import SOURCE_ROOT
from offline.sim.reduction import (
    ReductionConfig,
    dense_checksum,
    farthest_points,
    load_selection,
    main,
    pearson_select,
    reduce_tool,
    removal_cost,
    voxel_subsample,
)


def check_selection(model, cloud, index, labels, P_initial, cfg_min_link=6):
    N = len(cloud.P_initial)
    assert 0.005 * N <= len(index) <= 0.02 * N, (len(index), N)
    assert len(np.unique(index)) == len(index) and index.min() >= 0 and index.max() < N
    np.testing.assert_allclose(P_initial, cloud.P_initial[index], atol=1e-9)
    np.testing.assert_array_equal(labels, cloud.labels[index])
    present = set(np.unique(cloud.labels))
    assert set(np.unique(labels)) == present  # every link with vertices is represented
    for link in present:
        if model.link_joint[link] >= 0:
            assert np.sum(labels == link) >= cfg_min_link, model.links[link]
    if cloud.part.any():  # the tool (part of link_6) keeps points for joint 6
        assert cloud.part[index].sum() >= cfg_min_link


@pytest.mark.parametrize("tool", ["none", "gripper"])
def test_fast_reduction_keeps_one_percent_and_every_link(tool):
    cfg = ReductionConfig.fast()
    sel = reduce_tool(tool, cfg, evaluate=False)
    from offline.sim.robot_mesh import kr6

    desc, _t, cloud = kr6(tool)
    check_selection(desc.model, cloud, sel.source_index, sel.labels, sel.P_initial, cfg.min_per_link)
    s = sel.steps
    assert s["dense"] > s["voxel"] > s["pearson"] > s["final"] == len(sel.source_index)
    # the selection is usable: noise-free poses come back exactly
    f = PoseFitter(desc.model, sel.P_initial, sel.labels)
    q = desc.model.random_poses(3, np.random.default_rng(0))
    q[:, [3, 5]] = np.clip(q[:, [3, 5]], -3.0, 3.0)
    for qi in q:
        assert np.abs(f.fit(desc.model.pose_points(qi, sel.P_initial, sel.labels)).q - qi).max() < 1e-6


def test_pearson_keeps_one_of_dependent_vertices(kr6_model):
    rng = np.random.default_rng(0)
    link = kr6_model.link_index["link_1"]  # moved by joint 1 alone (vertical axis through the origin)
    ray = np.array([np.cos(0.3), np.sin(0.3), 0.0])
    # 4 copies of one point, 5 more at the same azimuth about axis 1 (other radius or height):
    # all perfectly correlated; 3 points at other azimuths
    P = np.concatenate([np.tile(0.1 * ray + [0, 0, 0.45], (4, 1)),
                        np.outer([0.05, 0.08, 0.12, 0.15, 0.2], ray)
                        + np.outer([0.3, 0.4, 0.5, 0.35, 0.45], [0, 0, 1]),
                        [[0.0, 0.1, 0.4], [-0.1, 0.0, 0.5], [0.05, -0.1, 0.3]]])
    labels = np.full(len(P), link)
    poses = kr6_model.random_poses(60, rng)
    keep = pearson_select(kr6_model, P, labels, poses, 0.995, 0)
    assert list(keep) == [8, 9, 10, 11]  # of the 9 on the ray the one farthest from the axis (largest motion)
    # a link that would keep too few gets the least correlated others added
    assert len(pearson_select(kr6_model, P, labels, poses, 0.995, 0, min_per_link=6)) == 6


def test_voxel_and_farthest_points():
    rng = np.random.default_rng(1)
    P = rng.uniform(0, 0.1, size=(2000, 3))
    lab = np.zeros(2000, dtype=int)
    idx = voxel_subsample(P, lab, 0.05)
    assert len(idx) == 8 and np.all(np.diff(idx) > 0)
    assert len(voxel_subsample(P, np.arange(2000) % 2, 0.05)) == 16  # per link
    f = farthest_points(P, 8)
    d = np.linalg.norm(P[f][:, None] - P[f][None], axis=-1) + np.eye(8)
    assert d.min() > 0.04  # spread out, unlike a random draw of 8
    assert len(farthest_points(P, 0)) == 0


def test_removal_cost_is_the_exact_leave_one_out(kr6_model):
    from offline.sim.robot_mesh import kr6

    _d, _t, cloud = kr6("gripper")
    idx = np.sort(np.concatenate([np.flatnonzero(cloud.labels == lk)[::150] for lk in range(1, 8)]))
    idx = idx[kr6_model.link_joint[cloud.labels[idx]] >= 0]
    P0, lab = cloud.P_initial[idx], cloud.labels[idx]
    f = PoseFitter(kr6_model, P0, lab)
    rng = np.random.default_rng(2)
    q = kr6_model.random_poses(1, rng)[0]
    cloud_q = kr6_model.pose_points(q, P0, lab) + rng.normal(scale=0.003, size=P0.shape)
    cost, q_hat = removal_cost(f, cloud_q)
    res = f.fit(cloud_q, mode="paper")
    J = f.jacobian(q_hat)
    w = np.where(res.kept, 1 / (1 + (res.residual / f.refine_scale) ** 2), 0.0)
    H = np.einsum("i,iaj,iak->jk", w, J, J)
    C = np.linalg.inv(H)
    for i in (0, len(P0) // 2, len(P0) - 1):
        Hi = H - w[i] * J[i].T @ J[i]
        brute = (np.diag(np.linalg.inv(Hi)) - np.diag(C)) / np.diag(C)
        np.testing.assert_allclose(cost[i], brute, rtol=1e-5, atol=1e-9)
    assert np.all(cost >= 0) and cost[:, 0].max() > 0


def test_cli_writes_selection_and_report(tmp_path):
    assert main(["--out", str(tmp_path), "--fast", "--tools", "none", "--no-eval",
                 "--report", str(tmp_path / "r.md")]) == 0
    d = json.loads((tmp_path / "keypoints_none.json").read_text())
    assert d["tool"] == "none" and len(d["source_index"]) == len(d["labels"]) == len(d["P_initial"])
    assert d["steps"]["final"] == len(d["source_index"]) and d["dense_count"] > 10000
    assert "| pearson |" in (tmp_path / "r.md").read_text()


@pytest.mark.parametrize("tool", ["none", "gripper"])
def test_committed_selection_matches_the_meshes(tool, kr6_model):
    from offline.sim.robot_mesh import kr6

    path = SOURCE_ROOT / "models" / f"keypoints_{tool}.json"
    assert path.is_file(), f"run python -m offline.sim.reduction --out models (missing {path})"
    desc, _t, cloud = kr6(tool)
    kp, d = load_selection(path, desc.model)
    assert d["dense_count"] == len(cloud.P_initial), "the dense cloud changed: rerun the reduction"
    assert len(d["dense_sha1"]) == 40 and dense_checksum(cloud.P_initial[:10]) != d["dense_sha1"]
    check_selection(desc.model, cloud, kp.source_index, kp.labels, kp.P_initial, d["config"]["min_per_link"])
    assert d["steps"]["final"] == len(kp)
