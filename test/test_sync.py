"""EncoderBuffer: joint positions at an image stamp (by stamp, never arrival), and bad joint_states."""
import numpy as np
import pytest

from armpose_ros.sync import EncoderBuffer, encoder_jumps

J = [f"joint_a{i}" for i in range(1, 7)]


def buf(**kw):
    kw.setdefault("tolerance_s", 0.02)
    return EncoderBuffer(J, **kw)


def test_interpolates_between_the_samples_around_the_stamp():
    b = buf()
    assert b.add(10.00, J, np.zeros(6)) == []
    assert b.add(10.01, J, np.ones(6)) == []
    look = b.lookup(10.0025)
    assert look.all and look.reason == ""
    np.testing.assert_allclose(look.positions, 0.25)
    np.testing.assert_allclose(b.lookup(10.01).positions, 1.0)  # exact sample


def test_pairs_by_stamp_not_by_arrival_order():
    b = buf()
    # the sample that arrives last (arrival 3.0) is the oldest by stamp that is still accepted
    b.add(5.00, J, np.full(6, 0.0), arrival=1.0)
    b.add(5.02, J, np.full(6, 2.0), arrival=2.0)
    b.add(5.04, J, np.full(6, 4.0), arrival=3.0)
    np.testing.assert_allclose(b.lookup(5.01).positions, 1.0)
    np.testing.assert_allclose(b.lookup(5.03).positions, 3.0)
    assert b.last_arrival == 3.0


def test_nearest_sample_within_tolerance_and_none_beyond():
    b = buf(tolerance_s=0.02)
    b.add(1.0, J, np.arange(6.0))
    b.add(1.01, J, np.arange(6.0) + 1)
    np.testing.assert_allclose(b.lookup(1.025).positions, np.arange(6.0) + 1)  # held, not extrapolated
    np.testing.assert_allclose(b.lookup(0.99).positions, np.arange(6.0))
    late = b.lookup(1.05)
    assert not late.any and "older than the image" in late.reason and "tolerance 0.020" in late.reason
    early = b.lookup(0.9)
    assert not early.any and "newer than the image" in early.reason
    assert "no encoder data" in buf().lookup(1.0).reason


def test_gap_in_the_middle_is_not_bridged():
    b = buf(tolerance_s=0.02)
    b.add(1.0, J, np.zeros(6))
    b.add(1.5, J, np.ones(6))
    look = b.lookup(1.25)
    assert not look.any and "gap" in look.reason


def test_name_mapping_any_order_extra_joints_ignored():
    enc = [f"kr6/{n}" for n in J]
    b = EncoderBuffer(J, enc, tolerance_s=0.01)
    names = ["gripper_finger"] + enc[::-1]
    pos = [99.0] + list(np.arange(6.0)[::-1])
    assert b.add(2.0, names, pos) == []
    np.testing.assert_allclose(b.lookup(2.0).positions, np.arange(6.0))
    with pytest.raises(ValueError, match="do not map"):
        EncoderBuffer(J, enc[:5])
    with pytest.raises(ValueError, match="unique"):
        EncoderBuffer(J, enc[:5] + enc[:1])


def test_nan_and_inf_are_reported_and_only_that_joint_is_lost():
    b = buf()
    q = np.arange(6.0)
    q[1], q[4] = np.nan, np.inf
    problems = b.add(3.0, J, q)
    assert len(problems) == 1 and "non-finite" in problems[0]
    assert "joint_a2=nan" in problems[0] and "joint_a5=inf" in problems[0]
    look = b.lookup(3.0)
    assert look.valid.tolist() == [True, False, True, True, False, True]
    assert "joint_a2" in look.reason and "joint_a5" in look.reason
    # a finite neighbour within the tolerance fills the joint in
    b.add(3.01, J, np.arange(6.0))
    assert b.lookup(3.0).all


def test_missing_and_duplicate_names():
    b = buf()
    problems = b.add(4.0, J[:4], np.zeros(4))
    assert problems == ["joint_states lacks joint(s) joint_a5, joint_a6"]
    assert b.lookup(4.0).valid.tolist() == [True] * 4 + [False] * 2
    problems = b.add(4.01, J + ["joint_a3"], [1.0, 1.0, 7.0, 1.0, 1.0, 1.0, 8.0])
    assert any("duplicate joint name(s) in joint_states: joint_a3" in p for p in problems)
    look = b.lookup(4.01)
    assert look.positions[2] == 0.0  # a3 is ambiguous at 4.01 (7 or 8): the 4.00 sample holds
    assert look.positions[0] == 1.0
    # a message with only unknown joints
    assert b.add(4.02, ["x", "y"], [0.0, 1.0])
    assert b.rejected == 1


def test_split_publishers_with_the_same_stamp_are_merged():
    b = buf()
    assert b.add(5.0, J[:3], [1.0, 2.0, 3.0]) != []  # the first time, a4..a6 were never seen
    assert b.add(5.0, J[3:], [4.0, 5.0, 6.0]) == []
    assert b.add(5.01, J[:3], [1.0, 2.0, 3.0]) == []  # a4..a6 seen recently: not "missing"
    assert "lacks joint(s) joint_a4, joint_a5, joint_a6" in b.add(5.6, J[:3], [1.0, 2.0, 3.0])[0]
    np.testing.assert_allclose(b.lookup(5.0).positions, [1, 2, 3, 4, 5, 6])
    assert len(b) == 3


def test_length_mismatch_and_zero_stamps_are_rejected():
    b = buf()
    assert "5 positions for 6 names" in b.add(1.0, J, np.zeros(5))[0]
    assert "stamp is zero" in b.add(0.0, J, np.zeros(6))[0]
    assert len(b) == 0 and b.rejected == 2
    assert not b.lookup(0.0).any


def test_stamps_going_backwards():
    b = buf(jump_reset_s=1.0)
    b.add(10.0, J, np.zeros(6))
    p = b.add(9.99, J, np.ones(6))
    assert "went backwards by 10.0 ms" in p[0] and len(b) == 1
    np.testing.assert_allclose(b.lookup(10.0).positions, 0.0)
    # a big jump back (bag loop, clock reset) clears the buffer and goes on
    p = b.add(2.0, J, np.ones(6))
    assert "jumped back" in p[0] and "cleared" in p[0]
    assert len(b) == 1 and b.newest_stamp == 2.0
    np.testing.assert_allclose(b.lookup(2.0).positions, 1.0)


def test_history_is_trimmed_and_staleness_by_arrival():
    b = buf(history_s=0.5, stale_after_s=0.2)
    assert b.is_stale(0.0) and b.age(0.0) == np.inf
    for k in range(100):
        b.add(1.0 + 0.01 * k, J, np.zeros(6), arrival=100.0 + 0.01 * k)
    assert len(b) <= 52 and b.newest_stamp == pytest.approx(1.99)
    assert not b.lookup(1.2).any  # forgotten
    assert not b.is_stale(101.1) and b.is_stale(101.3)


# --- the encoder's own jumps on its full-rate stream (the monitor's step check)
def _stream(T=1.0, rate=100.0):
    t = np.arange(0.0, T, 1.0 / rate)
    # joint 1 accelerates hard (770 deg/s^2 at the peaks), joint 2 jumps by 5 deg at 0.6 s
    q = np.stack([1.5 * np.sin(3.0 * t), 0.2 * t + np.radians(5.0) * (t >= 0.6)], axis=1)
    return t, q


def test_encoder_jumps_find_an_offset_and_not_a_hard_acceleration():
    t, q = _stream()
    j = np.degrees(encoder_jumps(t, q, 0.55, 0.65))
    assert abs(j[1] - 5.0) < 0.01
    assert abs(j[0]) < 0.3  # between two 10 ms samples the prediction holds; between 33-66 ms frames it would not
    assert np.degrees(encoder_jumps(t, q, 0.2, 0.55))[1] == pytest.approx(0.0, abs=1e-9)  # before the jump: none
    # the increments just after a jump are not taken for jumps back (median of three velocities)
    assert abs(np.degrees(encoder_jumps(t, q, 0.605, 0.7))[1]) < 0.01


def test_encoder_jumps_skip_gaps_and_nans():
    t, q = _stream()
    keep = (t < 0.4) | (t > 0.62)  # a 0.22 s dropout around the jump: its return is not measured
    assert np.degrees(encoder_jumps(t[keep], q[keep], 0.5, 0.7))[1] == pytest.approx(0.0, abs=1e-9)
    q2 = q.copy()
    q2[::2, 0] = np.nan  # joint 1 at 50 Hz (split publishers): still predicted on its own samples
    j = np.degrees(encoder_jumps(t, q2, 0.55, 0.65))
    assert abs(j[0]) < 1.0 and abs(j[1] - 5.0) < 0.01
    assert (encoder_jumps(t[:4], q[:4], 0.0, 1.0) == 0.0).all()  # too few samples to predict


def test_buffer_jumps_between_two_image_stamps():
    t, q = _stream()
    buf = EncoderBuffer(["a", "b"])
    for s, row in zip(t, q, strict=True):
        buf.add(s, ["b", "a"], [row[1], row[0]])
    assert abs(np.degrees(buf.jumps(0.57, 0.6 + 1e-6))[1] - 5.0) < 0.01
    assert abs(np.degrees(buf.jumps(0.6 + 1e-6, 0.63))[1]) < 0.01  # the next frame: no jump
    assert abs(np.degrees(buf.jumps(None, 0.65))[1] - 5.0) < 0.01  # no previous frame: the last 0.1 s
