"""Robot model against the KR6 facts (DH table, home frames) and eq. (1)-(2)."""
import numpy as np
import pytest

from armpose_ros.kinematics import RobotModel

# standard DH (a, alpha, d, theta offset, theta sign) from the robot facts file
DH = [(0.025, -np.pi / 2, 0.400, 0.0, -1), (0.455, 0.0, 0.0, 0.0, 1), (0.035, -np.pi / 2, 0.0, -np.pi / 2, 1),
      (0.0, np.pi / 2, 0.420, 0.0, -1), (0.0, -np.pi / 2, 0.0, 0.0, 1), (0.0, 0.0, 0.080, np.pi, -1)]


def dh_fk(q):
    T = np.eye(4)
    for (a, alpha, d, off, sign), qi in zip(DH, q, strict=True):
        th = sign * qi + off
        ct, st, ca, sa = np.cos(th), np.sin(th), np.cos(alpha), np.sin(alpha)
        T = T @ np.array([[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st],
                          [0, sa, ca, d], [0, 0, 0, 1]])
    return T


def test_tool0_matches_dh_table(kr6_model, rng):
    q = kr6_model.random_poses(1000, rng)
    T = kr6_model.frame(q, "tool0")
    ref = np.stack([dh_fk(qi) for qi in q])
    assert np.abs(T - ref).max() < 1e-9


def test_home_frame_origins(kr6_model):
    expected_mm = {"link_1": (0, 0, 400), "link_2": (25, 0, 400), "link_3": (480, 0, 400), "link_4": (480, 0, 435),
                   "link_5": (900, 0, 435), "link_6": (980, 0, 435), "tool0": (980, 0, 435)}
    H = kr6_model.home_frames
    for link, xyz in expected_mm.items():
        np.testing.assert_allclose(H[kr6_model.link_index[link], :3, 3] * 1000, xyz, atol=1e-9)
        if link != "tool0":
            np.testing.assert_allclose(H[kr6_model.link_index[link], :3, :3], np.eye(3), atol=1e-12)


def test_joints_equal_urdf(kr6_model):
    assert kr6_model.joint_names == [f"joint_a{i}" for i in range(1, 7)]
    axes = [(0, 0, -1), (0, 1, 0), (0, 1, 0), (-1, 0, 0), (0, 1, 0), (-1, 0, 0)]
    lim = [(-170, 170), (-190, 45), (-120, 156), (-185, 185), (-120, 120), (-350, 350)]
    origins = [(0, 0, 0.4), (0.025, 0, 0), (0.455, 0, 0), (0, 0, 0.035), (0.42, 0, 0), (0.08, 0, 0)]
    for j, ax, (lo, hi), o in zip(kr6_model.revolute, axes, lim, origins, strict=True):
        np.testing.assert_allclose(j.axis, ax)
        np.testing.assert_allclose(np.degrees([j.lower, j.upper]), (lo, hi), atol=1e-9)
        np.testing.assert_allclose(j.origin[:3, 3], o, atol=1e-12)


def test_p_ref_is_link_frame_applied_to_p_initial(kr6_cloud, rng):
    desc, _tool, cloud = kr6_cloud
    m = desc.model
    q = m.random_poses(5, rng)
    P_ref = m.pose_points(q, cloud.P_initial, cloud.labels)
    T = m.link_frames(q)
    for link in np.unique(cloud.labels):
        sel = cloud.labels == link
        # eq. (2): the point in its link frame, then the link's pose transform
        p_link = cloud.P_initial[sel] - m.home_frames[link, :3, 3]
        for b in range(len(q)):
            expected = p_link @ T[b, link, :3, :3].T + T[b, link, :3, 3]
            np.testing.assert_allclose(P_ref[b, sel], expected, atol=1e-12)
    single = np.stack([m.pose_points(qi, cloud.P_initial, cloud.labels) for qi in q])
    np.testing.assert_allclose(single, P_ref, atol=1e-12)


def test_home_pose_leaves_cloud_unchanged(kr6_cloud):
    desc, _tool, cloud = kr6_cloud
    P = desc.model.pose_points(np.zeros(6), cloud.P_initial, cloud.labels)
    np.testing.assert_allclose(P, cloud.P_initial, atol=1e-12)


def test_dense_cloud_labels_every_link(kr6_cloud):
    desc, tool, cloud = kr6_cloud
    m = desc.model
    for link in ["base_link"] + [f"link_{i}" for i in range(1, 7)]:
        assert (cloud.labels == m.link_index[link]).sum() > 100, link
    assert len(np.unique(np.round(cloud.P_initial, 6), axis=0)) >= len(cloud.P_initial) * 0.99
    assert (cloud.part.sum() > 0) == (tool.name != "none")
    # home pose bounding box of the facts file (without a tool)
    robot = cloud.P_initial[cloud.part == 0]
    np.testing.assert_allclose(robot.min(0) * 1000, (-221, -139, 0), atol=1.5)
    np.testing.assert_allclose(robot.max(0) * 1000, (980, 137, 509), atol=1.5)


def test_tool_breaks_joint6_symmetry():
    """Rotating joint 6 must move the default tool's points but barely the bare flange's."""
    from offline.sim.robot_mesh import kr6
    for name, expect_large in (("gripper", True), ("none", False)):
        desc, _tool, cloud = kr6(name)
        sel = cloud.labels == desc.model.link_index["link_6"]
        q = np.zeros(6)
        q2 = q.copy()
        q2[5] = np.pi / 2
        P0 = desc.model.pose_points(q, cloud.P_initial[sel], cloud.labels[sel])
        P1 = desc.model.pose_points(q2, cloud.P_initial[sel], cloud.labels[sel])
        # chamfer distance between the rotated and unrotated link-6 clouds
        d = np.sqrt(((P1[:, None] - P0[None]) ** 2).sum(-1)).min(1).mean()
        assert (d > 0.005) == expect_large, (name, d)


def test_batch_shapes_and_wrong_dof(kr6_model):
    assert kr6_model.link_frames(np.zeros((3, 6))).shape == (3, len(kr6_model.links), 4, 4)
    with pytest.raises(ValueError, match="expected 6 joint angles"):
        kr6_model.link_frames(np.zeros(5))


def test_model_roundtrip_through_dict(kr6_model, rng):
    m2 = RobotModel.from_dict(kr6_model.to_dict())
    q = kr6_model.random_poses(10, rng)
    np.testing.assert_allclose(m2.link_frames(q), kr6_model.link_frames(q), atol=0)
    assert m2.joint_names == kr6_model.joint_names


def test_the_shipped_metadatas_kinematics_are_the_urdfs(kr6_model, rng):
    """The runtime's robot (the model metadata, which the tests above check against the robot's facts) is the
    URDF's."""
    from offline.sim.description import load_description

    urdf = load_description().model
    assert urdf.joint_names == kr6_model.joint_names
    np.testing.assert_allclose(urdf.lower, kr6_model.lower, atol=0)
    np.testing.assert_allclose(urdf.upper, kr6_model.upper, atol=0)
    q = urdf.random_poses(200, rng)
    np.testing.assert_allclose(urdf.link_frames(q), kr6_model.link_frames(q), atol=1e-12)


def test_missing_urdf_names_the_path(tmp_path):
    from offline.sim.description import load_description

    p = tmp_path / "nope.urdf"
    with pytest.raises(FileNotFoundError, match="nope.urdf"):
        load_description(p)


def test_urdf_with_missing_joint_names_it(tmp_path):
    from offline.sim.description import load_description

    urdf = tmp_path / "two.urdf"
    urdf.write_text("""<robot name="two"><link name="base_link"/><link name="l1"/>
      <joint name="joint_a1" type="revolute"><parent link="base_link"/><child link="l1"/>
      <axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="0" velocity="1"/></joint></robot>""")
    d = load_description(urdf)  # any URDF loads
    assert d.model.joint_names == ["joint_a1"]
    with pytest.raises(ValueError, match="joint_a2"):
        load_description(urdf, required_joints=["joint_a1", "joint_a2"])


def test_user_urdf_with_package_uri(tmp_path):
    """A user's URDF with package:// meshes resolves through package_dirs."""
    from offline.sim.description import load_description

    (tmp_path / "pkg" / "meshes").mkdir(parents=True)
    import trimesh
    trimesh.creation.box(extents=(0.1, 0.1, 0.1)).export(tmp_path / "pkg" / "meshes" / "b.stl")
    urdf = tmp_path / "r.urdf"
    urdf.write_text("""<robot name="r"><link name="base_link"><visual><geometry>
      <mesh filename="package://my_pkg/meshes/b.stl"/></geometry></visual></link><link name="l1"/>
      <joint name="j1" type="revolute"><parent link="base_link"/><child link="l1"/><origin xyz="0 0 1"/>
      <axis xyz="0 1 0"/><limit lower="-1" upper="1" effort="0" velocity="1"/></joint></robot>""")
    d = load_description(urdf, package_dirs={"my_pkg": tmp_path / "pkg"})
    assert d.visuals[0].mesh == tmp_path / "pkg" / "meshes" / "b.stl"
    with pytest.raises(FileNotFoundError, match="other_pkg"):
        urdf.write_text(urdf.read_text().replace("my_pkg", "other_pkg"))
        load_description(urdf)
