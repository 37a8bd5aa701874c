"""FaultMonitor: offset, slow drift, stuck encoder, noise bursts, dropout, low confidence, hysteresis."""
import numpy as np
import pytest

from armpose_ros.monitor import LOW_CONFIDENCE, FaultMonitor, Level, MonitorConfig, RaisedBy, RateMeter, Window

J = tuple(f"joint_a{i}" for i in range(1, 7))
WARN = (3.0, 3.0, 4.0, 6.0, 6.0, 12.0)
ERROR = (6.0, 6.0, 8.0, 12.0, 12.0, 25.0)
DT = 1 / 30


def monitor(**kw):
    cfg = dict(persistence_s=0.5, clear_fraction=0.7, clear_time_s=1.0, min_confidence=0.99, stale_after_s=2.0)
    cfg.update(kw)
    return FaultMonitor(MonitorConfig(J, WARN, ERROR, **cfg))


def motion(t):
    """A smooth arm motion (rad), all joints moving."""
    return np.radians([30 * np.sin(0.5 * t), -40 + 20 * np.sin(0.7 * t), 30 + 15 * np.cos(0.4 * t),
                       60 * np.sin(0.3 * t), 40 * np.sin(0.6 * t), 170 * np.sin(0.2 * t)])


def run(mon, T, encoder, confidence=None, estimate=motion):
    """Feed frames at 30 Hz for T seconds; returns times (N,) and levels (N, 6)."""
    ts = np.arange(0.0, T, DT)
    levels = []
    for t in ts:
        enc = encoder(t)
        conf = np.ones(6) if confidence is None else confidence(t)
        levels.append([r.level for r in mon.update(t, estimate(t), conf, enc)])
    return ts, np.array(levels)


def first(ts, mask):
    idx = np.flatnonzero(mask)
    return ts[idx[0]] if idx.size else None


def test_constant_offset_raises_error_on_that_joint_only_after_persistence_and_clears():
    mon = monitor()

    def enc(t):
        q = motion(t)
        if 2.0 <= t < 5.0:
            q[2] += np.radians(10.0)
        return q

    ts, lv = run(mon, 9.0, enc)
    others = np.delete(lv, 2, axis=1)
    assert (others == Level.OK).all()
    t_err = first(ts, lv[:, 2] == Level.ERROR)
    assert 2.0 + 0.5 <= t_err <= 2.0 + 0.5 + 2 * DT
    assert first(ts, lv[:, 2] == Level.WARN) is None  # 10 deg exceeds both thresholds at once
    t_ok = first(ts, (ts > 5.0) & (lv[:, 2] == Level.OK))
    assert 5.0 + 1.0 <= t_ok <= 5.0 + 1.0 + 2 * DT
    assert (lv[(ts >= 2.5 + 2 * DT) & (ts < 6.0), 2] == Level.ERROR).all()
    r = mon.reports()[2]
    assert r.checked and r.level == Level.OK and np.degrees(r.discrepancy) < 1e-6


def test_slow_drift_warns_then_errors():
    mon = monitor()

    def enc(t):  # encoder a2 drifts at 1 deg/s
        q = motion(t)
        q[1] += np.radians(1.0 * t)
        return q

    ts, lv = run(mon, 8.0, enc)
    t_warn = first(ts, lv[:, 1] >= Level.WARN)
    t_err = first(ts, lv[:, 1] == Level.ERROR)
    assert 3.5 <= t_warn <= 3.5 + 2 * DT
    assert 6.5 <= t_err <= 6.5 + 2 * DT
    assert (np.delete(lv, 1, axis=1) == Level.OK).all()


def test_stuck_encoder_while_the_arm_moves():
    mon = monitor()
    stuck = motion(1.0)[0]

    def enc(t):
        q = motion(t)
        if t >= 1.0:
            q[0] = stuck
        return q

    ts, lv = run(mon, 6.0, enc)
    # a1 moves at up to 15 deg/s: the stuck reading leaves the 6 deg band soon after t = 1
    t_err = first(ts, lv[:, 0] == Level.ERROR)
    assert t_err is not None and 1.5 < t_err < 3.0
    assert (lv[ts < 1.4, 0] == Level.OK).all()
    assert (np.delete(lv, 0, axis=1) == Level.OK).all()


def test_noise_bursts_shorter_than_the_persistence_do_not_alarm():
    mon = monitor()
    rng = np.random.default_rng(0)

    def enc(t):
        q = motion(t) + np.radians(rng.normal(0, 0.5, 6))  # 0.5 deg encoder/estimate noise
        if (t % 1.0) < 0.3:  # 30 deg glitches of 0.3 s every second on a4
            q[3] += np.radians(30.0)
        return q

    ts, lv = run(mon, 6.0, enc)
    assert (lv == Level.OK).all()


def test_dropout_keeps_the_level_then_goes_stale_and_recovers():
    mon = monitor(stale_after_s=1.0)

    def enc(t):
        if 1.0 <= t < 1.5 or 4.0 <= t < 6.0:
            return None  # no encoder data at these image stamps
        q = motion(t)
        if t >= 3.0:
            q[4] += np.radians(20.0)
        return q

    ts, lv = run(mon, 8.0, enc)
    assert (lv[ts < 3.5] == Level.OK).all()  # a short dropout: no false alarm
    assert (lv[(ts >= 3.6) & (ts < 5.0), 4] == Level.ERROR).all()  # raised, kept through the dropout start
    stale = lv[(ts >= 5.1) & (ts < 6.0)]
    assert (stale == Level.STALE).all()  # > stale_after_s without a comparison: all joints STALE
    assert (lv[ts >= 6.0, 4] == Level.ERROR).all() and (np.delete(lv[ts >= 6.0], 4, axis=1) == Level.OK).all()
    mon2 = monitor()
    rep = mon2.update(0.0, motion(0), np.ones(6), None)
    assert all(r.level == Level.OK and "no encoder value" in r.message and not r.checked for r in rep)


def test_nan_encoder_value_on_one_joint_is_not_compared():
    mon = monitor()
    enc = motion(0.0)
    enc[5] = np.nan
    rep = mon.update(0.0, motion(0.0), np.ones(6), enc)
    assert [r.checked for r in rep] == [True] * 5 + [False]
    assert "not compared" in rep[5].message and rep[5].level == Level.OK


def test_low_confidence_never_alarms_and_says_so():
    mon = monitor()

    def enc(t):
        q = motion(t)
        q[4] += np.radians(30.0)  # a5 disagrees badly, but the camera cannot see it until t = 3
        return q

    def conf(t):
        c = np.ones(6)
        c[4] = 0.2 if t < 3.0 else 0.9
        return c

    ts = np.arange(0.0, 5.0, DT)
    reps = [mon.update(t, motion(t), conf(t), enc(t)) for t in ts]
    low = [r[4] for r, t in zip(reps, ts, strict=True) if t < 3.0]
    assert all(r.level == Level.OK and r.message == LOW_CONFIDENCE and not r.checked for r in low)
    assert all(np.isfinite(r.discrepancy) for r in low)  # still reported, just not judged
    lv = np.array([r[4].level for r in reps])
    t_err = first(ts, lv == Level.ERROR)
    assert 3.5 <= t_err <= 3.5 + 2 * DT  # persistence counts from when it became checkable


def test_coverage_is_the_share_of_recent_frames_that_were_checked():
    """a2: sure for 6 s, then too vague for anything; a3: vague enough for ERROR only; a4 without an encoder value
    for the last 2 s.  Over the last 10 s at t = 12: a2 checked in 40 %, a3 at ERROR only, a4 in 80 %."""
    mon = monitor(coverage_window_s=10.0)
    assert np.isnan(mon.coverage()[0]).all()
    cfg = mon.config  # a3: a confidence that can check ERROR (8 deg) but not WARN (4 deg)
    c3 = next(c for c in np.linspace(0.3, 0.99, 300) if cfg.checkable(c, ERROR[2]) and not cfg.checkable(c, WARN[2]))
    for t in np.arange(0.0, 12.0 + DT / 2, DT):
        conf = np.ones(6)
        conf[1] = 1.0 if t < 6.0 else 0.05
        conf[2] = c3
        enc = motion(t).copy()
        if t >= 10.0:
            enc[3] = np.nan
        mon.update(t, motion(t), conf, enc)
    w, e = mon.coverage()
    assert w[0] == pytest.approx(1.0) and e[0] == pytest.approx(1.0)
    assert w[1] == pytest.approx(0.4, abs=0.01) and e[1] == pytest.approx(0.4, abs=0.01)
    assert w[2] == 0.0 and e[2] == pytest.approx(1.0)
    assert w[3] == pytest.approx(0.8, abs=0.01) and e[3] == pytest.approx(0.8, abs=0.01)
    with pytest.raises(ValueError, match="coverage_window_s"):
        MonitorConfig(J, WARN, ERROR, coverage_window_s=0.0)


def test_hysteresis_holds_the_level_between_the_thresholds():
    mon = monitor(persistence_s=0.2, clear_time_s=0.5)
    q = np.zeros(6)
    for k, t in enumerate(np.arange(0.0, 4.0, DT)):
        d = 9.0 if t < 1.0 else (7.0 if k % 2 else 6.0)  # above 8 first, then between 0.7 x 8 and 8
        enc = q.copy()
        enc[2] = np.radians(d)
        rep = mon.update(t, q, np.ones(6), enc)
        if t > 0.3:
            assert rep[2].level == Level.ERROR
    # below 0.7 x 8 = 5.6 deg but above 0.7 x 4 = 2.8: ERROR clears to WARN after clear_time
    for t in np.arange(4.0, 5.0, DT):
        enc = q.copy()
        enc[2] = np.radians(4.0)
        lvl = mon.update(t, q, np.ones(6), enc)[2].level
    assert lvl == Level.WARN


def test_wrapped_difference():
    mon = monitor(persistence_s=0.0)
    est = np.radians([179.0, 0, 0, 0, 0, -10.0])
    enc = np.radians([-179.0, 0, 0, 0, 0, 350.0])  # a6 at 350 deg looks like -10 deg
    rep = mon.update(0.0, est, np.ones(6), enc)
    assert np.degrees(rep[0].discrepancy) == pytest.approx(2.0)
    assert np.degrees(rep[5].discrepancy) == pytest.approx(0.0, abs=1e-9)
    assert all(r.level == Level.OK for r in rep)


def test_time_going_backwards_restarts_the_timers():
    mon = monitor(persistence_s=0.5)
    enc = np.radians([0, 0, 20.0, 0, 0, 0])
    for t in np.arange(10.0, 10.4, DT):
        mon.update(t, np.zeros(6), np.ones(6), enc)
    rep = mon.update(0.0, np.zeros(6), np.ones(6), enc)  # replay restarted
    assert rep[2].level == Level.OK
    for t in np.arange(0.0, 0.6, DT):
        rep = mon.update(t, np.zeros(6), np.ones(6), enc)
    assert rep[2].level == Level.ERROR


def test_config_is_validated():
    with pytest.raises(ValueError, match="6 values"):
        MonitorConfig(J, WARN[:5], ERROR)
    with pytest.raises(ValueError, match="below its ERROR"):
        MonitorConfig(J, ERROR, WARN)
    with pytest.raises(ValueError, match="clear_fraction"):
        MonitorConfig(J, WARN, ERROR, clear_fraction=1.5)
    assert [r.level for r in monitor().reports()] == [Level.STALE] * 6


def test_rate_meter_and_window():
    rm = RateMeter(window_s=1.0)
    for k in range(31):
        rm.tick(k / 30)
    assert rm.rate(1.0) == pytest.approx(30.0, rel=0.05)
    assert rm.rate(10.0) == 0.0
    w = Window(size=10)
    for v in range(20):
        w.add(v)
    assert len(w) == 10 and w.last == 19 and w.percentile(50) == pytest.approx(14.5)


def test_the_wrist_twin_is_not_an_alarm_but_a_single_joint_offset_still_is():
    """The camera cannot tell q from its wrist flip (same flange and tool): an estimate that read the twin agrees
    with a healthy encoder; a 15 deg offset on joint 5 (ERROR at 12) is still an ERROR on joint 5 alone."""
    from offline.sim.robot_mesh import kr6

    robot = kr6("gripper")[0].model
    assert robot.has_wrist_flip
    q = np.radians([20.0, -50.0, 30.0, 40.0, 35.0, -60.0])
    tw = robot.wrist_flip(q)
    assert np.allclose(robot.link_frames(q)[-1], robot.link_frames(tw)[-1], atol=1e-12)  # the same flange pose
    assert np.degrees(np.abs(tw - q))[3:].min() > 30 and robot.in_limits(tw)
    assert robot.wrist_flip(robot.wrist_flip(q)) is not None

    def twin_estimate(t):
        return robot.wrist_flip(motion(t))

    mon = FaultMonitor(MonitorConfig(J, WARN, ERROR), equivalent=robot.wrist_flip)
    _ts, lv = run(mon, 3.0, motion, estimate=twin_estimate)
    assert (lv == Level.OK).all()
    r = mon.reports()
    assert np.allclose([x.estimate for x in r], motion(_ts[-1]), atol=1e-9)  # reported: the twin nearest the encoder
    # without the twin the same frames are alarms on joints 4-6
    _ts, lv = run(monitor(), 3.0, motion, estimate=twin_estimate)
    assert (lv[-1, 3:] == Level.ERROR).all()

    def enc(t):
        e = motion(t)
        e[4] += np.radians(15.0)
        return e

    mon = FaultMonitor(MonitorConfig(J, WARN, ERROR), equivalent=robot.wrist_flip)
    ts, lv = run(mon, 3.0, enc, estimate=twin_estimate)
    assert (np.delete(lv, 4, axis=1) == Level.OK).all() and lv[-1, 4] == Level.ERROR


def test_the_shoulder_twin_is_not_an_alarm_but_a_stuck_joint_1_still_is():
    """A single image with link 1 hidden is read as q or as its shoulder near-twin (q1 + 180, -180 - q2, -q3):
    an estimate that read the twin agrees with a healthy encoder; a stuck joint 1 encoder is still an ERROR on
    joint 1 alone."""
    from offline.sim.robot_mesh import kr6

    robot = kr6("gripper")[0].model

    def motion_1(t):  # joint 1 sweeps 20-60 deg, the rest as in motion(): the twin within the limits throughout
        q = motion(t)
        q[0] = np.radians(40.0 + 20.0 * np.sin(1.2 * t))
        return q

    q = motion_1(0.7)
    tw = robot.shoulder_twin(q)
    assert tw is not None and np.allclose(robot.shoulder_twin(tw), q)  # an involution
    assert np.degrees(np.abs(tw - q))[0] > 100 and np.allclose(tw[3:], q[3:])
    assert all(robot.in_limits(x) for x in robot.image_twins(q)) and len(robot.image_twins(q)) == 3

    def twin_estimate(t):
        return robot.shoulder_twin(motion_1(t))

    mon = FaultMonitor(MonitorConfig(J, WARN, ERROR), equivalent=robot.image_twins)
    ts, lv = run(mon, 3.0, motion_1, estimate=twin_estimate)
    assert (lv == Level.OK).all()
    assert np.allclose([x.estimate for x in mon.reports()], motion_1(ts[-1]), atol=1e-9)

    def stuck(t):
        e = motion_1(t)
        e[0] = motion_1(1.0)[0] if t > 1.0 else e[0]
        return e

    mon = FaultMonitor(MonitorConfig(J, WARN, ERROR), equivalent=robot.image_twins)
    ts, lv = run(mon, 3.0, stuck, estimate=twin_estimate)
    assert (lv[:, 1:] == Level.OK).all() and lv[-1, 0] == Level.ERROR


def test_a_threshold_is_checked_only_when_the_estimate_is_precise_enough_for_it():
    """confidence c = P(|error| < 2 deg) of a Gaussian error; a threshold is checkable when P(|error| < thr) >= 0.99,
    i.e. thr >= 2.58 sigma: an estimate too vague for WARN can still check a large ERROR threshold."""
    from scipy.special import erf

    cfg = MonitorConfig(J, WARN, ERROR)
    for sigma in (0.5, 2.0, 5.0):
        c = erf(2.0 / (np.sqrt(2.0) * sigma))
        assert cfg.checkable(c, 2.60 * sigma) and not cfg.checkable(c, 2.55 * sigma)
    assert cfg.checkable(1.0, 0.01) and not cfg.checkable(0.0, 179.0) and not cfg.checkable(np.nan, 179.0)

    sigma4 = erf(2.0 / (np.sqrt(2.0) * 4.0))  # sigma 4 deg: checks thresholds >= 10.3 deg

    def conf(t):
        c = np.ones(6)
        c[2] = sigma4
        return c

    def enc(t):
        e = motion(t)
        e[2] += np.radians(30.0)  # far above joint 3's ERROR threshold (8 deg), sigma 4 deg cannot check WARN (4)
        return e

    wide = (3.0, 3.0, 4.0, 6.0, 6.0, 12.0), (6.0, 6.0, 12.0, 12.0, 12.0, 25.0)
    mon = FaultMonitor(MonitorConfig(J, *wide))
    ts, lv = run(mon, 2.0, enc, confidence=conf)
    assert lv[-1, 2] == Level.ERROR and (lv[:, [0, 1, 3, 4, 5]] == Level.OK).all()
    r = mon.reports()[2]
    assert r.checked and "ERROR threshold only" in r.message
    mon = FaultMonitor(MonitorConfig(J, (3.0, 3.0, 4.0, 6.0, 6.0, 12.0), (6.0, 6.0, 8.0, 12.0, 12.0, 25.0)))
    ts, lv = run(mon, 2.0, enc, confidence=conf)  # ERROR at 8 deg < 10.3: joint 3 cannot be checked at all
    assert (lv[:, 2] == Level.OK).all() and mon.reports()[2].message == LOW_CONFIDENCE


def test_short_unconfident_gaps_pause_the_persistence_long_ones_restart_it():
    def enc(t):
        e = motion(t)
        e[1] += np.radians(10.0)  # above joint 2's ERROR threshold (6 deg) from t = 0
        return e

    def gappy(gap_s):
        def conf(t):
            c = np.ones(6)
            if 0.3 <= t < 0.3 + gap_s:
                c[1] = 0.05  # cannot be checked
            return c
        return conf

    ts, lv = run(monitor(), 2.0, enc, confidence=gappy(0.2))  # 0.3 s above, 0.2 s unchecked, then above again
    t_err = first(ts, lv[:, 1] == Level.ERROR)
    assert 0.5 - DT / 2 <= t_err <= 0.5 + DT  # the gap neither broke nor reset the run: raised at 0.5 s as without it
    ts, lv = run(monitor(), 2.0, enc, confidence=gappy(0.6))  # longer than the persistence: start over at 0.9 s
    t_err = first(ts, lv[:, 1] == Level.ERROR)
    assert 0.9 + 0.5 - DT <= t_err <= 0.9 + 0.5 + 2 * DT


def test_a_raised_level_is_held_while_the_joint_cannot_be_checked():
    """An ERROR raised on a confident joint stays ERROR (saying it cannot be checked now) while the camera loses
    the joint, instead of flickering to OK, and clears only once checked frames agree again."""
    from armpose_ros.monitor import HELD

    mon = monitor()

    def enc(t):
        q = motion(t)
        if t < 2.0:
            q[1] += np.radians(10.0)  # a2 off by 10 deg until t = 2, then healthy
        return q

    def conf(t):
        c = np.ones(6)
        c[1] = 0.05 if 1.5 <= t < 3.0 else 1.0  # a2 not checkable from 1.5 to 3 s
        return c

    ts = np.arange(0.0, 5.0, DT)
    reps = [mon.update(t, motion(t), conf(t), enc(t))[1] for t in ts]
    lv = np.array([r.level for r in reps])
    assert first(ts, lv == Level.ERROR) <= 0.5 + 2 * DT
    gap = [r for r, t in zip(reps, ts, strict=True) if 1.5 <= t < 3.0]
    assert all(r.level == Level.ERROR and not r.checked and LOW_CONFIDENCE in r.message and HELD in r.message
               for r in gap)
    t_ok = first(ts, (ts > 1.0) & (lv == Level.OK))  # checked again from 3 s, agreeing: clears after clear_time_s
    assert 3.0 + 1.0 <= t_ok <= 3.0 + 1.0 + 2 * DT
    assert reps[-1].message == "encoder agrees with the camera"


def test_the_twin_is_found_with_the_wrist_read_badly_and_near_a_limit():
    """Seen in the long fault-detection run: the arm's shoulder twin read (joint 2 at its -190 deg limit, so the
    estimate's twin lands a few degrees outside it) with the wrist far off.  The shoulder twin is still the nearer
    reading: the sum of the discrepancies decides (the largest was the wrist's, the same for both), and a twin a
    little outside a limit is put on it rather than dropped."""
    from armpose_ros.monitor import nearest_twin
    from offline.sim.robot_mesh import kr6

    robot = kr6("gripper")[0].model
    enc = np.radians([133.4, -190.0, 97.8, 60.9, -91.4, 73.3])
    est = np.radians([-46.8, 12.8, -90.3, -90.7, -95.7, 56.0])  # the twin of enc, 3-8 deg off; the wrist not
    tw = robot.shoulder_twin(est)
    assert tw is not None and robot.in_limits(tw) and np.isclose(np.degrees(tw[1]), -190.0)
    chosen, d = nearest_twin(est, enc, robot.image_twins)
    assert np.degrees(d[:3]).max() < 10.0, np.degrees(d)
    assert robot.shoulder_twin(np.radians([-20.0, 30.0, 0.0, 0.0, 0.0, 0.0])) is None  # joint 2 -210: no twin


def test_a_large_fault_stays_on_its_joint_when_a_twin_is_nearer_the_encoder():
    """Fault isolation: a twin that differs from the reading by 30 deg on joint 1 and 8 deg on joint 2, and an
    encoder 25 deg off on joint 1.  Chosen by nearness to the encoder, the twin wins (5 + 8 < 25 + 0 deg) and
    puts the discrepancy on joint 2 while joint 1 looks right; chosen by the encoder-seeded fit, which the image
    takes back to the truth on joint 1, the reading wins and only joint 1 is raised."""
    from armpose_ros.monitor import nearest_twin

    truth = np.radians([10.0, -40.0, 30.0, 20.0, 30.0, 40.0])
    twin = lambda q: q + np.radians([30.0, 8.0, 0, 0, 0, 0])  # noqa: E731
    enc = truth + np.radians([25.0, 0, 0, 0, 0, 0])
    _, d_enc = nearest_twin(truth, enc, twin)
    assert np.degrees(d_enc[0]) < 6 and np.degrees(d_enc[1]) > 7  # the old choice: moved onto joint 2
    mon = monitor()
    for t in np.arange(0.0, 3.0, DT):
        reps = mon.update(t, truth, np.ones(6), enc, seeded=truth - enc)
    assert [r.level for r in reps] == [Level.ERROR] + [Level.OK] * 5, [r.message for r in reps]
    assert np.isclose(np.degrees(reps[0].discrepancy), 25.0)


# --- the step check: an encoder jumping against the camera, below the absolute thresholds
STEP = dict(warn_deg=(10.0,) * 6, error_deg=(20.0,) * 6, step_warn_deg=(3.0,) * 6, step_error_deg=(8.0,) * 6,
            step_window_s=0.5, step_baseline_s=1.0, step_persistence_s=0.3, step_hold_s=5.0)


def step_monitor(**kw):
    cfg = dict(STEP, persistence_s=0.5, clear_fraction=0.7, clear_time_s=1.0, min_confidence=0.99, stale_after_s=2.0)
    cfg.update(kw)
    w, e = cfg.pop("warn_deg"), cfg.pop("error_deg")
    return FaultMonitor(MonitorConfig(J, w, e, **cfg))


def biased(t):
    """The camera's estimate: the motion plus a slowly changing error of up to 4 deg and 0.5 deg frame noise (the
    same noise at the same time)."""
    rng = np.random.default_rng(int(round(t * 1000)))
    return motion(t) + np.radians(4.0 * np.sin(0.3 * t + np.arange(6)) + rng.normal(0, 0.5, 6))


def test_step_check_catches_a_small_offset_that_the_absolute_thresholds_cannot():
    def enc(t):
        q = motion(t)
        if 4.0 <= t < 7.0:
            q[0] += np.radians(5.0)
        return q

    ts, lv = run(step_monitor(), 11.0, enc, estimate=biased)
    t_warn = first(ts, lv[:, 0] >= Level.WARN)
    assert t_warn is not None and 4.0 + 0.3 <= t_warn <= 4.0 + 0.8  # persistence plus half the recent window
    assert (lv[:, 0] <= Level.WARN).all()  # 5 deg is below the step ERROR threshold
    t_ok = first(ts, (ts > 7.0) & (lv[:, 0] == Level.OK))
    assert t_ok is not None and t_ok <= 7.0 + 1.0  # the encoder jumped back: cleared
    assert (lv[ts > t_ok, 0] == Level.OK).all()
    assert (np.delete(lv, 0, axis=1) == Level.OK).all()
    # the same offset without the step check: never seen
    ts, lv = run(step_monitor(step_warn_deg=None, step_error_deg=None), 11.0, enc, estimate=biased)
    assert (lv == Level.OK).all()


def test_a_large_jump_is_a_step_error_and_the_report_says_why():
    mon = step_monitor()

    def enc(t):
        q = motion(t)
        if t >= 4.0:
            q[1] -= np.radians(12.0)  # below the absolute WARN of 10 deg? no: 12 exceeds it, but it takes 0.5 s
        return q

    ts, lv = run(mon, 4.7, enc, estimate=biased)
    assert lv[-1, 1] == Level.ERROR and (np.delete(lv, 1, axis=1) == Level.OK).all()
    rep = mon.reports()[1]
    assert rep.step_level == Level.ERROR and "encoder jumped -12.0 deg" in rep.message, rep.message
    assert 8.0 < np.degrees(rep.step) < 16.0


def test_a_step_alarm_that_does_not_come_back_clears_after_the_hold_time_and_its_return_raises_nothing():
    """A lasting offset's step alarm clears after step_hold_s (a lasting offset is the evidence check's from there); the
    encoder's later jump back to the truth undoes that alarm's jump and raises nothing of its own."""
    mon = step_monitor(warn_deg=(20.0,) * 6, error_deg=(30.0,) * 6)

    def enc(t):
        q = motion(t)
        if 3.0 <= t < 11.0:
            q[2] += np.radians(6.0)
        return q

    ts, lv = run(mon, 14.0, enc, estimate=biased)
    t_warn = first(ts, lv[:, 2] >= Level.WARN)
    assert t_warn is not None and t_warn < 4.0
    t_ok = first(ts, (ts > t_warn) & (lv[:, 2] == Level.OK))
    assert t_ok is not None and abs(t_ok - (t_warn + 5.0)) < 2 * DT  # step_hold_s
    assert (lv[ts > t_ok, 2] == Level.OK).all()  # not raised again: neither while it lasts nor at the return (11 s)
    assert (np.delete(lv, 2, axis=1) == Level.OK).all()


def test_step_glitches_shorter_than_the_window_do_not_alarm_and_off_joints_never_do():
    def est(t):
        q = biased(t)
        if (t % 2.0) < 0.2:  # 25 deg estimation glitches of 0.2 s every 2 s on a3
            q[2] += np.radians(25.0)
        return q

    ts, lv = run(step_monitor(warn_deg=(30.0,) * 6, error_deg=(40.0,) * 6), 10.0, motion, estimate=est)
    assert (lv == Level.OK).all()

    def enc(t):
        q = motion(t)
        q[4] += np.radians(12.0) * (t >= 3.0)
        return q

    off = (3.0, 3.0, 3.0, 3.0, 180.0, 3.0)
    cfg = dict(warn_deg=(20.0,) * 6, error_deg=(30.0,) * 6, step_error_deg=(8.0, 8.0, 8.0, 8.0, 180.0, 8.0))
    ts, lv = run(step_monitor(step_warn_deg=off, **cfg), 6.0, enc, estimate=biased)
    assert (lv[:, 4] == Level.OK).all()  # 180: this joint's step check is off (and 12 + 4 deg is below its WARN)
    ts, lv = run(step_monitor(step_warn_deg=(3.0,) * 6, **dict(cfg, step_error_deg=(8.0,) * 6)), 6.0, enc,
                 estimate=biased)
    assert (lv[:, 4] == Level.ERROR).any()  # on: the same jump is seen


def test_step_config_is_validated():
    with pytest.raises(ValueError, match="go together"):
        MonitorConfig(J, WARN, ERROR, step_warn_deg=WARN)
    with pytest.raises(ValueError, match="step WARN threshold must be below"):
        MonitorConfig(J, WARN, ERROR, step_warn_deg=ERROR, step_error_deg=WARN)
    with pytest.raises(ValueError, match="step_window_s"):
        MonitorConfig(J, WARN, ERROR, step_warn_deg=WARN, step_error_deg=ERROR, step_hold_s=0.0)
    MonitorConfig(J, WARN, ERROR, step_warn_deg=(180.0,) * 6, step_error_deg=(180.0,) * 6)  # all off: valid


def test_step_check_on_the_full_rate_encoder_stream_ignores_an_uneven_frame_rate():
    """Frames dropped while the node is busy make the frames' encoder values stray from a constant-velocity
    prediction by degrees while the arm accelerates; the full-rate stream (EncoderBuffer.jumps) does not."""
    from armpose_ros.sync import EncoderBuffer

    def enc(t):
        q = motion(t)
        q[0] = 1.0 * np.sin(4.0 * t)  # joint 1 accelerates hard (up to 900 deg/s^2)
        if 12.0 <= t < 14.0:
            q[1] += np.radians(5.0)  # a real 5 deg offset on joint 2
        return q

    def est(t):
        q = motion(t)
        q[0] = 1.0 * np.sin(4.0 * t)
        # the camera's reading of joint 1 switches between two fits 6 deg apart, now and then
        return q + np.radians(4.0 * np.sin(0.3 * t + np.arange(6)) + 6.0 * ((t % 2.5) < 1.0) * (np.arange(6) == 0))

    rng = np.random.default_rng(3)
    frames = np.arange(0.0, 16.0, DT)
    frames = frames[rng.uniform(size=frames.size) < 0.6]  # 40 % of the frames dropped
    buf = EncoderBuffer(J, history_s=2.0)
    samples = np.arange(0.0, 16.05, 0.01)
    by_frame, full = step_monitor(warn_deg=(20.0,) * 6, error_deg=(30.0,) * 6), \
        step_monitor(warn_deg=(20.0,) * 6, error_deg=(30.0,) * 6)
    lv_frame, lv_full, k, prev = [], [], 0, None
    for t in frames:
        while k < samples.size and samples[k] <= t + 0.005:
            buf.add(samples[k], J, enc(samples[k]))
            k += 1
        e = buf.lookup(t).positions
        lv_frame.append([r.level for r in by_frame.update(t, est(t), np.ones(6), e)])
        lv_full.append([r.level for r in full.update(t, est(t), np.ones(6), e, buf.jumps(prev, t))])
        prev = t
    lv_frame, lv_full = np.array(lv_frame), np.array(lv_full)
    healthy = (frames < 12.0) | (frames > 15.5)
    assert (lv_frame[healthy, 0] >= Level.WARN).any()  # the camera's switch + a stray frame value: a false alarm
    assert (lv_full[healthy] == Level.OK).all()
    t_warn = first(frames, lv_full[:, 1] >= Level.WARN)
    assert t_warn is not None and 12.0 < t_warn < 13.0  # the real offset is still found


def test_an_encoder_jump_on_the_full_rate_stream_warns_alone_and_the_camera_can_make_it_an_error():
    """step_jump_warn: a jump of the step WARN threshold between two encoder samples raises WARN at the frame it is
    seen, even when the camera is too vague to confirm it; a camera that shows it makes it an ERROR."""
    def enc(t):
        q = motion(t)
        if 4.0 <= t < 7.0:
            q[3] += np.radians(10.0)
        return q

    def vague(t):  # the camera has no reading of joint 4: it confirms nothing
        q = biased(t)
        q[3] = np.nan
        return q

    def feed(mon, est):
        """Levels and joint 4's messages; the jumps as EncoderBuffer.jumps reports them (at 4 s and back at 7 s)."""
        ts, lv, msg, prev = np.arange(0.0, 10.0, DT), [], [], -1.0
        for t in ts:
            jump = np.zeros(6)
            jump[3] = np.radians(10.0) * (prev < 4.0 <= t) - np.radians(10.0) * (prev < 7.0 <= t)
            reps = mon.update(t, est(t), np.ones(6), enc(t), jump)
            lv.append([r.level for r in reps])
            msg.append(reps[3].message)
            prev = t
        return ts, np.array(lv), msg

    cfg = dict(warn_deg=(40.0,) * 6, error_deg=(50.0,) * 6, step_error_deg=(8.0,) * 6, step_hold_s=1.5)
    ts, lv, msg = feed(step_monitor(step_jump_warn=True, **cfg), vague)
    k = np.flatnonzero(lv[:, 3] >= Level.WARN)[0]
    assert 4.0 <= ts[k] < 4.0 + DT  # at once
    assert "jumped +10.0 deg between two samples" in msg[k], msg[k]
    assert (lv[(ts >= 4.0 + 1.5 + DT) & (ts < 7.0), 3] == Level.OK).all()  # cleared after the hold
    assert (lv[ts >= 7.0, 3] == Level.OK).all()  # the jump back undoes it: the encoder's return raises nothing
    assert (np.delete(lv, 3, axis=1) == Level.OK).all()
    # off: without the camera nothing raises it
    ts, lv, _ = feed(step_monitor(step_jump_warn=False, **cfg), vague)
    assert (lv[:, 3] == Level.OK).all()
    # a camera that sees it confirms the jump: ERROR (10 deg is above the step ERROR threshold of 8)
    ts, lv, msg = feed(step_monitor(step_jump_warn=True, **cfg), biased)
    assert lv[np.flatnonzero(ts >= 4.0)[0], 3] == Level.WARN
    k = np.flatnonzero(lv[:, 3] == Level.ERROR)[0]
    assert 4.0 + 0.3 <= ts[k] <= 4.0 + 0.8 and "camera did not follow" in msg[k], msg[k]


# --- the evidence check: the seeded fit's discrepancy over time --------------------------------------------------
def _evidence_monitor(short=(5.0,) * 6, long=(3.0,) * 6, **kw):
    return FaultMonitor(MonitorConfig(J, (90.0,) * 6, (120.0,) * 6, evidence_short_s=10.0, evidence_long_s=60.0,
                                      evidence_short_warn_deg=short, evidence_long_warn_deg=long, **kw))


def _run_evidence(mon, seeded_deg, t0=0.0, t1=20.0, rate=10.0, encoder=None):
    """Frames at ``rate`` Hz with a perfect blind estimate and the seeded discrepancy ``seeded_deg(t)`` (6,) deg."""
    enc = np.zeros(6) if encoder is None else encoder
    out = []
    for t in np.arange(t0, t1, 1.0 / rate):
        reps = mon.update(t, enc, np.ones(6), enc, seeded=np.radians(seeded_deg(t)))
        out.append((t, reps))
    return out


def test_a_lasting_offset_is_raised_by_the_evidence_once_the_window_has_filled():
    mon = _evidence_monitor()
    off = np.array([8.0, 0, 0, 0, 0, 0])
    out = _run_evidence(mon, lambda t: off, t1=12.0)
    first = next(t for t, reps in out if reps[0].level == Level.WARN)
    assert first == pytest.approx(8.0, abs=0.11)  # 0.8 of the 10 s window: no verdict from a few frames
    t, reps = out[-1]
    r = reps[0]
    assert r.raised_by == RaisedBy.EVIDENCE and r.evidence_level == Level.WARN
    assert np.degrees(r.evidence) == pytest.approx(8.0) and r.evidence_window == 10.0
    assert "the camera sees this joint +8.0 deg from the encoder over the last 10 s" in r.message
    assert all(x.level == Level.OK for x in reps[1:])  # the fault's joint alone


def test_the_evidence_ignores_bursts_and_the_noise_below_its_threshold():
    rng = np.random.default_rng(3)
    mon = _evidence_monitor(short=(5.0,) * 6, long=(5.0,) * 6)
    noise = rng.normal(0, 2.0, size=(2000, 6))

    def seeded(t):
        d = noise[int(t * 10) % 2000].copy()
        if 30.0 <= t < 30.5:
            d[1] = 60.0  # half a second of a wild reading
        return d
    out = _run_evidence(mon, seeded, t1=120.0)
    assert all(r.level == Level.OK for _, reps in out for r in reps)


def test_the_evidence_raises_error_at_its_factor_and_clears_when_the_camera_agrees_again():
    mon = _evidence_monitor(short=(5.0,) * 6, long=(180.0,) * 6)
    out = _run_evidence(mon, lambda t: np.array([0, 0, 12.0 if t < 30 else 0.0, 0, 0, 0]), t1=50.0)
    levels = {round(t, 1): reps[2].level for t, reps in out}
    assert levels[10.0] == Level.ERROR  # 12 >= 2 x 5
    assert levels[34.0] == Level.ERROR  # the window's median still holds the fault
    assert levels[45.0] == Level.OK  # the whole window agrees: cleared


def test_a_long_small_offset_is_found_by_the_long_window_only():
    mon = _evidence_monitor(short=(5.0,) * 6, long=(3.0,) * 6)
    out = _run_evidence(mon, lambda t: np.array([0, 0, 0, 0, 4.0, 0]), t1=60.0)
    levels = [(t, reps[4]) for t, reps in out]
    assert all(r.level == Level.OK for t, r in levels if t < 47.9)  # 0.8 of the 60 s window
    assert levels[-1][1].level == Level.WARN and levels[-1][1].evidence_window == 60.0


def test_no_encoder_value_is_no_evidence():
    mon = _evidence_monitor()
    enc = np.array([np.nan, 0, 0, 0, 0, 0])
    out = _run_evidence(mon, lambda t: np.full(6, 8.0), t1=12.0, encoder=enc)
    assert all(reps[0].level != Level.WARN for _, reps in out)
    assert out[-1][1][1].level == Level.WARN


def test_the_evidence_windows_are_checked():
    with pytest.raises(ValueError, match="go together"):
        MonitorConfig(J, WARN, ERROR, evidence_short_warn_deg=(5.0,) * 6)
    with pytest.raises(ValueError, match="evidence windows"):
        MonitorConfig(J, WARN, ERROR, evidence_short_warn_deg=(5.0,) * 6, evidence_long_warn_deg=(3.0,) * 6,
                      evidence_short_s=20.0, evidence_long_s=10.0)


# --- what the messages say: no OK wording where nothing was compared or the level says otherwise

def test_a_joint_whose_thresholds_cannot_be_exceeded_is_not_called_in_agreement():
    """WARN 179 / ERROR 180 deg cannot be exceeded by a wrapped discrepancy: at 114 deg the joint is not 'agreeing',
    it is not checked by the camera's thresholds; with the step check on it is OK (that check can fail), with every
    check off it is STALE."""
    from armpose_ros.monitor import Check

    w, e = list(STEP["warn_deg"]), list(STEP["error_deg"])
    w[3], e[3] = 179.0, 180.0
    est = lambda t: motion(t) + np.radians([0, 0, 0, 114.0, 0, 0])  # noqa: E731
    for kw, level, says in ((dict(warn_deg=tuple(w), error_deg=tuple(e)), Level.OK, "watched by the step check"),
                            (dict(warn_deg=tuple(w), error_deg=tuple(e), step_warn_deg=None, step_error_deg=None),
                             Level.STALE, "no other check of this joint is on")):
        mon = step_monitor(**kw)
        run(mon, 1.0, motion, estimate=est)
        r = mon.reports()[3]
        assert r.level == level and r.check == Check.THRESHOLDS_OFF and not r.checked, r
        assert "agrees" not in r.message and "not checked by the camera at 114.0 deg" in r.message, r.message
        assert says in r.message and "WARN 179, ERROR 180 deg" in r.message
        assert mon.reports()[0].check == Check.WARN_AND_ERROR  # the others are compared as before
        assert np.isnan(mon.coverage()[0][3]) or mon.coverage()[0][3] == 0.0


def test_an_encoder_dropout_goes_stale_also_on_a_joint_the_camera_cannot_check():
    """Joint 4 with its thresholds off (the shipped wrist's) and joint 5 at low confidence lose their encoder value for
    2.5 s: both go STALE after stale_after_s like the others, saying why (the long run once missed two such dropouts
    on joint 4: a joint the camera could not check was never called stale)."""
    from armpose_ros.monitor import Check

    w, e = list(WARN), list(ERROR)
    w[3], e[3] = 179.0, 180.0
    mon = FaultMonitor(MonitorConfig(
        J, tuple(w), tuple(e), persistence_s=0.5, clear_fraction=0.7, clear_time_s=1.0, min_confidence=0.99,
        stale_after_s=1.0, step_warn_deg=(3.0,) * 6, step_error_deg=(8.0,) * 6))
    conf = np.array([1.0, 1.0, 1.0, 1.0, 0.01, 1.0])

    def enc(t):
        q = motion(t)
        if 2.0 <= t < 4.5:
            q[3:5] = np.nan
        return q

    ts, lv = [], []
    for t in np.arange(0.0, 6.0, DT):
        reps = mon.update(t, motion(t), conf, enc(t))
        ts.append(t)
        lv.append([r.level for r in reps])
        if abs(t - 4.0) < DT / 2:
            assert [reps[j].check for j in (3, 4)] == [Check.STALE] * 2, reps[3:5]
            assert all("no encoder value for" in reps[j].message for j in (3, 4))
    ts, lv = np.array(ts), np.array(lv)
    assert (lv[(ts > 3.1) & (ts < 4.5)][:, 3:5] == Level.STALE).all()
    assert (lv[ts < 2.9][:, 3:5] != Level.STALE).all() and (lv[ts >= 4.6][:, 3:5] != Level.STALE).all()
    assert (lv[:, [0, 1, 2, 5]] == Level.OK).all()


def test_an_error_threshold_that_cannot_be_exceeded_leaves_a_warn_only_check():
    from armpose_ros.monitor import Check

    mon = FaultMonitor(MonitorConfig(J, WARN[:5] + (100.0,), ERROR[:5] + (179.5,)))
    r = mon.update(0.0, motion(0), np.ones(6), motion(0))[5]
    assert r.check == Check.WARN_ONLY and r.checked


def test_during_an_encoder_dropout_no_joint_says_it_agrees():
    mon = monitor()
    run(mon, 1.0, motion)
    nan = np.full(6, np.nan)
    reps = mon.update(1.0, motion(1.0), np.ones(6), nan)
    assert all(r.level == Level.OK and r.message == "not compared: no encoder value at this image" for r in reps)
    assert all("agrees" not in r.message for r in reps)


def test_a_step_error_does_not_end_by_saying_the_encoder_agrees():
    mon = step_monitor()

    def enc(t):
        q = motion(t)
        if t >= 4.0:
            q[1] -= np.radians(9.0)  # a step ERROR (8 deg), below the absolute WARN (10 deg)
        return q

    run(mon, 4.6, enc)
    r = mon.reports()[1]
    assert r.level == Level.ERROR and r.raised_by == RaisedBy.STEP, r.message
    assert "encoder jumped -9.0 deg and the camera did not follow" in r.message
    assert "encoder agrees" not in r.message and "within the absolute thresholds (9.0 deg)" in r.message, r.message


def test_the_reported_estimate_is_wrapped():
    """Joint 6 read as 350 deg and as -10 deg is the same pose: it is reported one way, in [-180, 180)."""
    mon = monitor()
    q = motion(0.0)
    for a6 in (350.0, -10.0, 710.0):
        est = q.copy()
        est[5] = np.radians(a6)
        enc = q.copy()
        enc[5] = np.radians(-10.0)
        r = mon.update(0.0, est, np.ones(6), enc)[5]
        assert np.degrees(r.estimate) == pytest.approx(-10.0)
        assert np.degrees(r.discrepancy) == pytest.approx(0, abs=1e-9)


def test_the_end_of_a_drift_on_a_joint_without_a_step_error_threshold_raises_nothing():
    """A drift that reached 15 deg on joint 4 (step ERROR off, as the shipped wrist's) ends with the encoder's jump back
    to the truth: the discrepancy falls from 15 deg to the camera's few, a return, not a new fault. The same jump from
    agreement (a real 15 deg step) is still raised."""
    cfg = dict(warn_deg=(40.0,) * 6, error_deg=(50.0,) * 6, step_warn_deg=(3.0, 3.0, 3.0, 5.0, 5.0, 180.0),
               step_error_deg=(8.0, 8.0, 8.0, 180.0, 180.0, 180.0))

    def drift(t):
        q = motion(t)
        if 2.0 <= t < 8.0:
            q[3] += np.radians(2.5 * (t - 2.0))  # 15 deg at 8 s, then back at once
        return q

    def step(t):
        q = motion(t)
        q[3] += np.radians(15.0) * (t >= 8.0)
        return q

    ts, lv = run(step_monitor(**cfg), 12.0, drift, estimate=biased)
    after = ts >= 8.0
    onsets = after[1:] & (lv[1:, 3] >= Level.WARN) & (lv[:-1, 3] == Level.OK)
    assert not onsets.any(), ts[1:][onsets]
    ts, lv = run(step_monitor(**cfg), 12.0, step, estimate=biased)
    assert (lv[ts >= 8.5, 3] >= Level.WARN).any()


def test_a_noisy_encoder_raises_one_alarm_that_ends_after_the_noise_not_a_new_one_at_its_end():
    """Noise of 6 deg on joint 2's encoder from 3 to 6 s (jumps back and forth every sample): the alarm is raised
    during it and held until the noise has stopped for STEP_JUMP_HOLD_S; the last jump, back to the truth, starts no
    alarm of its own."""
    from armpose_ros.monitor import STEP_JUMP_HOLD_S

    ts = np.arange(0.0, 10.0, DT)
    for seed in range(8):  # the noise's last sample decides how the old rules read its end: several
        rng = np.random.default_rng(seed)
        noise = np.where((ts >= 3.0) & (ts < 6.0), rng.normal(0.0, 6.0, ts.size), 0.0)
        mon = step_monitor(warn_deg=(40.0,) * 6, error_deg=(50.0,) * 6, step_jump_warn=True)
        lv = []
        for k, t in enumerate(ts):
            enc = motion(t)
            enc[1] += np.radians(noise[k])
            jump = np.zeros(6)
            jump[1] = np.radians(noise[k] - (noise[k - 1] if k else 0.0))
            lv.append([r.level for r in mon.update(t, biased(t), np.ones(6), enc, jump)])
        lv = np.array(lv)
        raised = lv[:, 1] >= Level.WARN
        assert raised[(ts >= 3.0) & (ts < 3.2)].any()
        onsets = ts[1:][raised[1:] & ~raised[:-1]]
        assert onsets.size >= 1 and (onsets < 6.0).all(), (seed, onsets)  # none at or after the noise's end
        assert (~raised[ts >= 6.0 + STEP_JUMP_HOLD_S + 1.5]).all()  # and it does end
        assert (np.delete(lv, 1, axis=1) == Level.OK).all()
