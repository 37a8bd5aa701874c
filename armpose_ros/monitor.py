"""Encoder-fault monitor: camera estimate vs encoder angles over time -> a level per joint.

Pure numpy, no rclpy.  For each joint the monitor compares the wrapped
difference ``|wrap(estimate - encoder)|`` with a WARN and an ERROR threshold:

* **persistence**: a level is raised only after its threshold was exceeded in
  every checked frame for ``persistence_s`` (short noise bursts do not alarm);
* **hysteresis**: a raised level clears only after the discrepancy stayed below
  ``clear_fraction`` x its threshold for ``clear_time_s``;
* **low confidence**: a threshold is checked only while the estimate is precise
  enough for it: the probability that the estimate's error is below the threshold
  is at least ``min_confidence`` (0.99).  The estimate's calibrated confidence is
  ``c = P(|error| < tol)`` for a Gaussian error (``tol`` = ``confidence_tolerance_deg``,
  the fitter's 2 deg), so ``P(|error| < thr) = erf(thr / tol * erfinv(c))``: a large
  ERROR threshold can be checked on an estimate too vague for the WARN one.  A
  joint with neither checkable says "cannot be checked now (low confidence)" and
  is never raised; a level raised before stays raised (shown, with that message)
  until the joint is checked again and clears, so an alarm does not flicker to OK
  while the camera loses the joint for a moment.  Unchecked frames
  neither break nor reset a run above (or below) a threshold; a gap of more than
  ``persistence_s`` without a check restarts the timers;
* **no encoder value** at an image stamp (dropout, NaN): the joint keeps its
  level and its timers; after ``stale_after_s`` without an encoder value it is STALE, also while the camera
  cannot check the joint;
* **step check** (``step_warn_deg`` / ``step_error_deg``, off unless set): the camera's
  absolute error on a joint is several degrees and changes slowly with the pose, so a small
  encoder offset hides under the absolute thresholds; but an offset is a *jump* of the encoder
  against the camera.  The median signed discrepancy of the last ``step_window_s`` is compared
  with its median over the ``step_baseline_s`` before; a change above a step threshold for
  ``step_persistence_s`` raises the level (WARN or ERROR, by the size of the jump) if the
  encoder itself jumped then (by ``step_encoder_fraction`` of the threshold since the last frame, beyond
  its constant-velocity prediction, measured on the encoder's full-rate stream when the caller passes
  it, as the node does: a jump of the camera's reading, which happens, is not the encoder's fault;
  a stuck or drifting encoder that jumps back to the truth is flagged too: it
  jumped); then the discrepancy just before the encoder's jump is kept as the
  reference: the level clears when the encoder jumps back (a jump the other way of at least
  ``clear_fraction`` x the first), when the discrepancy is back within
  ``clear_fraction`` x the step WARN threshold of the reference for ``clear_time_s``, or after ``step_hold_s``
  (the new discrepancy becomes the reference; the absolute thresholds still watch it).  It looks
  at the frames with an encoder value and an estimate, whatever the absolute checks' confidence: what it tests is
  the change of the camera's error, not its size (``step_min_confidence`` can leave out
  the vaguest frames);
* **image twins**: poses the camera cannot tell apart (``equivalent``, e.g.
  ``RobotModel.image_twins``: the spherical wrist's flip, joint 4 + 180 deg, joint 5
  negated, joint 6 + 180 deg, which puts the flange and the tool at the same place,
  and the shoulder's near-twin, joint 1 + 180 deg, joint 2 -> -180 - joint 2, joint 3
  negated, which a single image with link 1 hidden reads either way) are equally
  good readings of the image, so the encoder is compared with the twin nearest to
  it; the reported estimate is that twin.  A fault that put the encoder exactly on
  a twin would go unseen (it moves three joints by tens of degrees at once).

* **evidence** (``evidence_*``, off unless set): the blind estimate's error depends on the pose and lasts as
  long as the pose does, so no single frame, and no threshold a healthy arm stays under, can tell a few
  degrees of lasting offset (a lost mastering present since start-up, a slow drift) from the network's
  error.  What can: the *encoder-seeded* fit (``update``'s ``seeded``: the same cloud fitted from the
  encoder's pose, :meth:`armpose_ros.estimator.Estimator.seeded`), whose signed discrepancy is the
  offset plus the network's pose-dependent error, and the median of it over a window in which the arm
  passes through several poses.  Two windows: ``evidence_short_s`` for large faults, found in seconds,
  and ``evidence_long_s`` for small lasting ones; each with per-joint WARN thresholds (ERROR at
  ``evidence_error_factor`` times them), checked once the window is ``evidence_min_fill`` full, cleared
  below ``clear_fraction`` of them.  The thresholds come from healthy replays
  (``benchmarks/offset_recovery.py``): the largest window median a healthy arm showed, with a margin.

Times are the image stamps (seconds), so replays at any speed behave the same.
Levels use diagnostic_msgs' numbering (OK 0, WARN 1, ERROR 2, STALE 3).
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field, replace
from enum import IntEnum, StrEnum

import numpy as np
from scipy.special import erf, erfinv

from .fitting import DEFAULT_ANGLE_TOLERANCE
from .kinematics import wrap_angle
from .params import PARAMETERS, resolve

_D = {k: p.default for k, p in PARAMETERS.items()}  # the node's defaults are the monitor's


class Level(IntEnum):
    OK = 0
    WARN = 1
    ERROR = 2
    STALE = 3


class Check(StrEnum):
    """What the camera compared of a joint in the last update: the data a scorer or a display reads (published as
    the joint status's ``check`` key), never the message's wording."""

    WARN_AND_ERROR = "warn_and_error"  # against both thresholds
    WARN_ONLY = "warn_only"  # against the WARN threshold; the ERROR one is off (UNREACHABLE_DEG or more)
    ERROR_ONLY = "error_only"  # too vague for the WARN threshold (or it is off): against the ERROR one only
    THRESHOLDS_OFF = "thresholds_off"  # both thresholds at UNREACHABLE_DEG or more: the camera's absolute check of
    # this joint cannot fail, so it is not made (the step and evidence checks may still watch the joint)
    LOW_CONFIDENCE = "low_confidence"  # too vague for either: cannot be checked now
    NO_ENCODER = "no_encoder"  # no encoder value at this image: not compared
    STALE = "stale"  # no estimate, no encoder data or no images for too long


class RaisedBy(StrEnum):
    """What raised a joint's WARN or ERROR (``raised by`` key)."""

    NONE = "none"  # the level is OK or STALE
    CAMERA = "camera"  # the absolute thresholds: the discrepancy itself
    STEP = "step"  # the step check: the encoder jumped and the camera did not follow
    ENCODER_JUMP = "encoder_jump"  # the encoder's implausible jump alone; the camera does not confirm it (yet)
    EVIDENCE = "evidence"  # the seeded fit's discrepancy over a window of frames (the evidence check)


LOW_CONFIDENCE = "cannot be checked now (low confidence)"
WARN_UNCHECKED = "ERROR threshold only (too vague for WARN)"
HELD = "level held until a check clears it"
NOT_COMPARED = "not compared: no encoder value at this image"
WITHIN = "within the absolute thresholds"  # after a step or evidence alarm: what the absolute check found
JUMP_ONLY = "the camera does not confirm it yet"  # in the message of an alarm raised by the encoder's jump alone
NOISY_WINDOW_S = 1.0  # two encoder jumps of the step WARN threshold within this long: the encoder is noisy
STEP_JUMP_HOLD_S = 1.5  # an alarm raised by the encoder's jump alone, the camera not confirming it, lasts this long
STEP_OFF = 180.0  # a step threshold this large (or larger) is never exceeded: the joint's step check is off
# an absolute threshold this large (or larger) is off: a wrapped discrepancy is at most 180 deg, and one near a half
# turn is an image twin's (the wrist flip), so a check at 179 / 180 deg cannot fail and is not called one
UNREACHABLE_DEG = 179.0
COVERAGE_WINDOW_S = 10.0


@dataclass(frozen=True)
class MonitorConfig:
    joint_names: tuple[str, ...]
    warn_deg: tuple[float, ...]
    error_deg: tuple[float, ...]
    persistence_s: float = _D["persistence_s"]
    clear_fraction: float = _D["clear_fraction"]
    clear_time_s: float = _D["clear_time_s"]
    min_confidence: float = _D["min_confidence"]  # required P(|estimate error| < threshold) to check a threshold
    stale_after_s: float = 2.0
    confidence_tolerance_deg: float = float(np.degrees(DEFAULT_ANGLE_TOLERANCE))  # confidence = P(|error| < this)
    coverage_window_s: float = COVERAGE_WINDOW_S  # FaultMonitor.coverage: share of the frames this long checked
    # step check (None: off); thresholds on the change of the signed discrepancy (deg), >= STEP_OFF: off
    step_warn_deg: tuple[float, ...] | None = None
    step_error_deg: tuple[float, ...] | None = None
    step_window_s: float = _D["step_window_s"]  # the recent window whose median is compared ...
    step_baseline_s: float = _D["step_baseline_s"]  # ... with the median of this long before it
    step_persistence_s: float = _D["step_persistence_s"]  # the change exceeds a step threshold this long first
    step_hold_s: float = _D["step_hold_s"]  # a step alarm whose discrepancy does not come back clears after this
    step_min_frames: int = 4  # frames needed in the recent window (twice that in the baseline)
    step_min_confidence: float = _D["step_min_confidence"]  # frames whose joint confidence is below this are left out
    step_encoder_fraction: float = _D["step_encoder_fraction"]  # the encoder itself jumped by this x the threshold
    # an encoder jump of the step WARN threshold on the full-rate stream (``update``'s ``encoder_jump``) raises WARN
    # at once, whatever the camera says: between two samples 10 ms apart no arm moves like that
    step_jump_warn: bool = _D["step_jump_warn"]
    # evidence check (None: off): windows (s) of the seeded discrepancy's median and their per-joint WARN thresholds
    evidence_short_s: float = _D["evidence_short_s"]
    evidence_long_s: float = _D["evidence_long_s"]
    evidence_short_warn_deg: tuple[float, ...] | None = None
    evidence_long_warn_deg: tuple[float, ...] | None = None
    evidence_error_factor: float = _D["evidence_error_factor"]
    evidence_min_fill: float = _D["evidence_min_fill"]  # a window is judged once it is this full (of its length)

    @classmethod
    def from_params(cls, p: dict, confidence_tolerance_deg: float | None = None) -> MonitorConfig:
        """The monitor of the node's parameters ``p`` (:mod:`armpose_ros.params`; missing ones at their defaults):
        the one mapping from parameters to settings, for the node and every offline tool."""
        p = resolve(p)
        tol = confidence_tolerance_deg
        extra = {} if tol is None else {"confidence_tolerance_deg": float(tol)}
        return cls(tuple(p["joint_names"]), tuple(float(x) for x in p["warn_threshold_deg"]),
                   tuple(float(x) for x in p["error_threshold_deg"]), persistence_s=float(p["persistence_s"]),
                   clear_fraction=float(p["clear_fraction"]), clear_time_s=float(p["clear_time_s"]),
                   min_confidence=float(p["min_confidence"]),
                   stale_after_s=max(float(p["encoder_timeout_s"]), float(p["persistence_s"])),
                   step_warn_deg=tuple(float(x) for x in p["step_warn_threshold_deg"]),
                   step_error_deg=tuple(float(x) for x in p["step_error_threshold_deg"]),
                   step_window_s=float(p["step_window_s"]), step_baseline_s=float(p["step_baseline_s"]),
                   step_persistence_s=float(p["step_persistence_s"]), step_hold_s=float(p["step_hold_s"]),
                   step_encoder_fraction=float(p["step_encoder_fraction"]), step_jump_warn=bool(p["step_jump_warn"]),
                   step_min_confidence=float(p["step_min_confidence"]),
                   evidence_short_s=float(p["evidence_short_s"]), evidence_long_s=float(p["evidence_long_s"]),
                   evidence_short_warn_deg=tuple(float(x) for x in p["evidence_short_warn_deg"]),
                   evidence_long_warn_deg=tuple(float(x) for x in p["evidence_long_warn_deg"]),
                   evidence_error_factor=float(p["evidence_error_factor"]),
                   evidence_min_fill=float(p["evidence_min_fill"]), **extra)

    def __post_init__(self):
        n = len(self.joint_names)
        if (self.step_warn_deg is None) != (self.step_error_deg is None):
            raise ValueError("step_warn_deg and step_error_deg go together (both or neither)")
        for key in ("warn_deg", "error_deg") + (("step_warn_deg", "step_error_deg") if self.step_warn_deg else ()):
            v = getattr(self, key)
            if len(v) != n:
                raise ValueError(f"{key} needs {n} values (one per joint {list(self.joint_names)}), got {len(v)}")
            if not all(np.isfinite(x) and x > 0 for x in v):
                raise ValueError(f"{key} must be positive, got {list(v)}")
        if any(w >= e for w, e in zip(self.warn_deg, self.error_deg, strict=True)):
            raise ValueError(f"each WARN threshold must be below its ERROR threshold: warn {list(self.warn_deg)}, "
                             f"error {list(self.error_deg)}")
        if self.step_warn_deg is not None:
            if any(w > e or (w == e and w < STEP_OFF)
                   for w, e in zip(self.step_warn_deg, self.step_error_deg, strict=True)):
                raise ValueError(f"each step WARN threshold must be below its step ERROR threshold: warn "
                                 f"{list(self.step_warn_deg)}, error {list(self.step_error_deg)}")
            if not (self.step_window_s > 0 and self.step_baseline_s > 0 and self.step_persistence_s >= 0
                    and self.step_hold_s > 0 and self.step_min_frames >= 1 and 0.0 <= self.step_min_confidence < 1.0
                    and 0.0 < self.step_encoder_fraction <= 1.0):
                raise ValueError("step_window_s, step_baseline_s and step_hold_s must be positive, "
                                 "step_persistence_s >= 0, step_min_frames >= 1, step_min_confidence in [0, 1), "
                                 "step_encoder_fraction in (0, 1]")
        if (self.evidence_short_warn_deg is None) != (self.evidence_long_warn_deg is None):
            raise ValueError("evidence_short_warn_deg and evidence_long_warn_deg go together (both or neither)")
        if self.evidence_short_warn_deg is not None:
            for key in ("evidence_short_warn_deg", "evidence_long_warn_deg"):
                v = getattr(self, key)
                if len(v) != n or not all(np.isfinite(x) and x > 0 for x in v):
                    raise ValueError(f"{key} needs {n} positive values, got {list(v)}")
            if not (0 < self.evidence_short_s <= self.evidence_long_s and self.evidence_error_factor >= 1.0
                    and 0.0 < self.evidence_min_fill <= 1.0):
                raise ValueError("evidence windows must satisfy 0 < evidence_short_s <= evidence_long_s, "
                                 "evidence_error_factor >= 1, evidence_min_fill in (0, 1]")
        if not 0.0 < self.clear_fraction <= 1.0:
            raise ValueError(f"clear_fraction must be in (0, 1], got {self.clear_fraction}")
        if self.persistence_s < 0 or self.clear_time_s < 0 or self.stale_after_s <= 0:
            raise ValueError("persistence_s and clear_time_s must be >= 0, stale_after_s > 0")
        if not 0.0 <= self.min_confidence < 1.0:
            raise ValueError(f"min_confidence must be in [0, 1), got {self.min_confidence}")
        if not self.coverage_window_s > 0:
            raise ValueError(f"coverage_window_s must be positive, got {self.coverage_window_s}")
        if not self.confidence_tolerance_deg > 0:
            raise ValueError(f"confidence_tolerance_deg must be positive, got {self.confidence_tolerance_deg}")

    def checkable(self, confidence, threshold_deg) -> np.ndarray:
        """Whether an estimate of this confidence (P(|error| < tol)) can check this threshold: P(|error| < threshold)
        >= min_confidence, for a Gaussian error (never for a threshold of ``UNREACHABLE_DEG`` or more: it cannot be
        exceeded, so checking it would only look like a check)."""
        c = np.clip(np.nan_to_num(np.asarray(confidence, dtype=float), nan=0.0), 0.0, 1.0)
        thr = np.asarray(threshold_deg, dtype=float)
        p = erf(thr / self.confidence_tolerance_deg * erfinv(c))
        # a threshold of 179 deg or more can never be exceeded (a wrapped difference is at most 180): no check
        return np.where(thr >= UNREACHABLE_DEG, False, np.where(c >= 1.0, True, p >= self.min_confidence))


@dataclass(frozen=True)
class JointReport:
    """One joint's state after an update; angles in radians (the node converts to degrees)."""

    name: str
    level: Level
    message: str
    encoder: float = np.nan
    estimate: float = np.nan  # the image twin nearest the encoder, wrapped to [-pi, pi)
    discrepancy: float = np.nan  # |wrapped difference|
    confidence: float = np.nan
    warn: float = np.nan
    error: float = np.nan
    checked: bool = False  # compared in the last update
    check: Check = Check.STALE  # what was compared (see Check)
    raised_by: RaisedBy = RaisedBy.NONE  # what raised a WARN or ERROR
    held: bool = False  # a level raised before, held while the joint cannot be checked
    seeded: float = np.nan  # the encoder-seeded fit's signed discrepancy this frame (rad; NaN: none)
    evidence: float = np.nan  # the signed median of the seeded discrepancy over the window that decides (rad)
    evidence_window: float = np.nan  # that window (s)
    evidence_level: Level = Level.OK  # the evidence check's own level (part of ``level``)
    step: float = np.nan  # the step check's change of the discrepancy (NaN: not enough frames or off)
    step_level: Level = Level.OK  # the step check's own level (part of ``level``)
    step_event: tuple | None = None  # the last step alarm: (stamp, level, encoder jump rad, discrepancy change rad)


@dataclass
class _Latch:
    """Raise/clear timing of one level of one joint."""

    active: bool = False
    above_since: float | None = None  # first stamp of the current run above the threshold
    below_since: float | None = None  # first stamp of the current run below the clear threshold
    last_t: float | None = None  # the last stamp this level was checked

    def step(self, t: float, d: float, thr: float, cfg: MonitorConfig) -> None:
        if self.last_t is not None and t - self.last_t > cfg.persistence_s:
            self.restart_timers()  # unchecked for longer than the persistence: start over
        self.last_t = t
        if not self.active:
            self.below_since = None
            if d >= thr:
                self.above_since = t if self.above_since is None else self.above_since
                if t - self.above_since >= cfg.persistence_s:
                    self.active, self.above_since = True, None
            else:
                self.above_since = None
        else:
            self.above_since = None
            if d < cfg.clear_fraction * thr:
                self.below_since = t if self.below_since is None else self.below_since
                if t - self.below_since >= cfg.clear_time_s:
                    self.active, self.below_since = False, None
            else:
                self.below_since = None

    def restart_timers(self) -> None:
        self.above_since = self.below_since = None
        self.last_t = None


@dataclass
class _Step:
    """The step check of one joint (see the module docstring): a jump of the signed discrepancy that is the
    encoder's own."""

    hist: deque = field(default_factory=deque)  # (stamp, signed discrepancy) of the frames looked at
    enc: tuple[float, float] | None = None  # (stamp, encoder) of the last frame with one
    velocities: deque = field(default_factory=lambda: deque(maxlen=3))  # of the encoder's last increments (rad/s)
    jumps: deque = field(default_factory=deque)  # (stamp, signed encoder jump) of the recent encoder jumps
    level: Level = Level.OK
    ref: float = np.nan  # while raised: the discrepancy before the jump
    raised_t: float | None = None
    above: dict = field(default_factory=dict)  # Level -> (first stamp of the run above its threshold, baseline then)
    below_since: float | None = None
    enc_jump: float = 0.0  # while raised: the encoder's signed jump
    event: tuple | None = None  # the last alarm: (stamp, level, encoder jump, discrepancy change); kept after it clears
    value: float = np.nan  # the last change (rad)
    last_jump: float = 0.0  # the last frame's encoder jump (rad)
    alone: bool = False  # raised by the encoder's jump alone (step_jump_warn), the camera not (yet) confirming it
    prior: float = 0.0  # the encoder jump of the last alarm, kept after it cleared until the encoder jumps back

    def encoder(self, t: float, e: float, warn: float, cfg: MonitorConfig, jump: float | None = None,
                error: float = np.inf) -> None:
        """An encoder value at a frame and the encoder's jump since the last frame: ``jump`` when the caller
        measured it on the encoder's full-rate stream (``sync.encoder_jumps``), else the frame value's distance from
        the constant-velocity prediction (the median velocity of the last three increments, so that one jump does
        not make the next increment look like one back).  At an even 30 Hz a healthy encoder stays within a
        fraction of a degree of that prediction; at an uneven frame rate (frames dropped while busy) an arm that
        accelerates hard strays by a degree or two, hence the full-rate stream in the node."""
        self.last_jump = 0.0
        if jump is not None:
            self.last_jump = float(jump) if np.isfinite(jump) else 0.0
        if self.enc is not None and t - self.enc[0] > cfg.step_window_s:
            self.last_jump = 0.0  # across a gap in the encoder's values (a dropout) no jump can be measured
        if self.enc is not None and t - self.enc[0] > cfg.step_baseline_s:
            self.velocities.clear()  # a long gap: no prediction across it
        if self.enc is not None and t > self.enc[0]:
            dt, de = t - self.enc[0], float(wrap_angle(e - self.enc[1]))
            if self.velocities and jump is None:
                self.last_jump = de - float(np.median(self.velocities)) * dt
            self.velocities.append(de / dt)
        # a noisy encoder: it jumped at least twice in the last second before this sample; its jumps back and forth
        # are one fault, whose alarm lasts until they stop (its last jump, back to the truth, is not a new one)
        noisy = sum(tj >= t - NOISY_WINDOW_S and abs(jmp) >= warn for tj, jmp in self.jumps) >= 2
        if abs(self.last_jump) >= cfg.step_encoder_fraction * warn:
            self.jumps.append((t, self.last_jump))
        self.enc = (t, e)
        while self.jumps and self.jumps[0][0] < t - max(NOISY_WINDOW_S, cfg.step_window_s + 2 * cfg.step_persistence_s):
            self.jumps.popleft()
        if noisy and self.level != Level.OK and abs(self.last_jump) >= warn:
            if self.alone:
                self.raised_t = t  # held STEP_JUMP_HOLD_S from the last jump
            return
        if self.level != Level.OK and self.last_jump * self.enc_jump < 0 and \
                abs(self.last_jump) >= cfg.clear_fraction * abs(self.enc_jump):
            self.restart()  # the encoder jumped back
            self.prior = 0.0
            return
        if self.level == Level.OK and self.returns(self.last_jump, cfg):
            self.prior = 0.0  # the encoder jumped back after its alarm cleared: a return to the truth, no new fault
            self.jumps.clear()
            return
        if self.alone and t - self.raised_t >= STEP_JUMP_HOLD_S:
            self.restart()
        pre = [r for tr, r in self.hist if tr >= t - cfg.step_persistence_s]
        before = float(np.median(pre)) if pre else 0.0  # the discrepancy just before this sample
        if abs(before) >= min(error, 2 * warn) and self.last_jump * before > 0 and \
                abs(self.last_jump) >= 0.5 * abs(before):
            return  # the encoder jumped towards what the camera saw, from far off: its return to the truth
        if jump is not None and cfg.step_jump_warn and self.level == Level.OK and abs(self.last_jump) >= warn:
            # no arm moves like that between two samples: WARN now, the camera may confirm it (ERROR) later
            self.level, self.ref, self.raised_t, self.enc_jump = Level.WARN, \
                float(np.median(pre)) if pre else np.nan, t, self.last_jump
            self.event, self.alone, self.below_since = (t, Level.WARN, self.last_jump, np.nan), True, None
            self.prior = self.last_jump

    def returns(self, jump: float, cfg: MonitorConfig) -> bool:
        """``jump`` undoes the last alarm's encoder jump (the other way, at least ``clear_fraction`` of it)."""
        return self.prior != 0.0 and jump * self.prior < 0 and abs(jump) >= cfg.clear_fraction * abs(self.prior)

    def _encoder_jump(self, since: float, thr: float, cfg: MonitorConfig) -> tuple[float, float]:
        """(stamp, size) of the largest encoder jump of at least ``step_encoder_fraction`` x ``thr`` since
        ``since`` ((nan, 0) if none)."""
        best = (np.nan, 0.0)
        for tj, jmp in self.jumps:
            if tj >= since and abs(jmp) >= cfg.step_encoder_fraction * thr and abs(jmp) > abs(best[1]):
                best = (tj, jmp)
        return best

    def step(self, t: float, r: float, warn: float, error: float, cfg: MonitorConfig, alarmed: bool = False) -> Level:
        h = self.hist
        if h and t - h[-1][0] > cfg.step_baseline_s:
            self.hist.clear()  # a long gap: the baseline is gone
        h.append((t, r))
        while h[0][0] <= t - cfg.step_window_s - cfg.step_baseline_s:
            h.popleft()
        ts = np.fromiter((x[0] for x in h), float, len(h))
        rs = np.fromiter((x[1] for x in h), float, len(h))
        recent = ts > t - cfg.step_window_s
        self.value = np.nan
        if recent.sum() < cfg.step_min_frames:
            return self.level
        m = float(np.median(rs[recent]))
        if self.level == Level.OK or self.alone:  # (raised by a jump alone: the camera may still confirm it)
            if (~recent).sum() < 2 * cfg.step_min_frames:
                self.above.clear()
                return self.level
            b = float(np.median(rs[~recent]))
            self.value = abs(float(wrap_angle(m - b)))
            for lvl, thr in ((Level.ERROR, error), (Level.WARN, warn)):
                if self.value < thr:
                    self.above.pop(lvl, None)
                    continue
                since, b0 = self.above.setdefault(lvl, (t, b))
                if t - since < cfg.step_persistence_s:
                    continue
                tj, jmp = self._encoder_jump(since - cfg.step_window_s, thr, cfg)
                # the discrepancy moved against the encoder's jump: the encoder jumped, not the camera's reading; unless
                # the jump brought the encoder most of its size back to what the camera sees, from an alarm or from a
                # disagreement of the step ERROR threshold (twice the WARN one where ERROR is off): its return to the
                # truth (the end of a stuck or drifting reading), not a new fault (from a smaller disagreement the
                # same test would hide an offset of the camera's own error's sign)
                pre = rs[(ts < tj) & (ts >= tj - cfg.step_persistence_s)]  # just before the encoder's jump
                pre = float(np.median(pre)) if pre.size else b0
                far = error if error < np.radians(STEP_OFF) else 2 * warn
                back = (alarmed and abs(pre) - abs(m) >= cfg.clear_fraction * abs(jmp)) or \
                    (abs(pre) >= far and abs(pre) - abs(m) >= 0.5 * abs(jmp))
                if jmp * float(wrap_angle(m - b0)) < 0 and not back:
                    size = max(self.value, abs(float(wrap_angle(m - pre))))  # also across the encoder's jump
                    if size >= error and abs(jmp) >= cfg.step_encoder_fraction * error:
                        lvl = Level.ERROR  # the jump is an ERROR's already (its run above started later)
                    if self.returns(jmp, cfg):  # the encoder came back: the camera agrees with it again
                        self.prior = 0.0
                        self.above.clear()
                        break
                    self.level, self.ref, self.raised_t, self.enc_jump = lvl, pre, t, jmp
                    self.event, self.alone, self.below_since = (t, lvl, jmp, size), False, None
                    self.prior = jmp
                    self.above.clear()
                    break
            if not self.alone:
                return self.level
        # raised: the jump's size decided the level; the camera's own error keeps changing with the pose while the
        # alarm is held, so the distance from the reference only decides when it clears
        self.value = abs(float(wrap_angle(m - self.ref)))
        if self.value < cfg.clear_fraction * warn:
            self.below_since = t if self.below_since is None else self.below_since
            if t - self.below_since >= cfg.clear_time_s:
                self.restart()  # back at the reference
        else:
            self.below_since = None
            if t - self.raised_t >= cfg.step_hold_s:
                self.restart()  # held long enough: the present discrepancy is the new reference (a lasting offset is
                # the evidence check's from there)
        return self.level

    def restart(self) -> None:
        self.hist.clear()
        self.level, self.ref, self.raised_t, self.below_since, self.enc_jump = Level.OK, np.nan, None, None, 0.0
        self.alone = False
        self.above.clear()


@dataclass
class _Evidence:
    """One joint's seeded discrepancies over the long window, and the evidence check's level (see the module doc)."""

    t: deque = field(default_factory=deque)
    d: deque = field(default_factory=deque)
    level: Level = Level.OK
    value: float = np.nan  # signed median of the window that decides (rad)
    window: float = np.nan  # its length (s)

    def add(self, t: float, d: float, start: float, warn: tuple[float, float], cfg: MonitorConfig) -> Level:
        """One frame's seeded discrepancy ``d`` (rad, NaN: none); ``warn``: (short, long) thresholds (rad)."""
        if np.isfinite(d):
            self.t.append(t)
            self.d.append(d)
        while self.t and self.t[0] < t - cfg.evidence_long_s:
            self.t.popleft()
            self.d.popleft()
        worst, self.value, self.window = Level.OK, np.nan, np.nan
        clear = True
        ts, ds = np.fromiter(self.t, float, len(self.t)), np.fromiter(self.d, float, len(self.d))
        for h, thr in zip((cfg.evidence_short_s, cfg.evidence_long_s), warn, strict=True):
            if thr >= np.radians(STEP_OFF) or not len(ts) or t - max(ts[0], start) < cfg.evidence_min_fill * h:
                continue  # off, or not enough of the window yet
            m = float(np.median(ds[ts >= t - h]))
            lvl = Level.ERROR if abs(m) >= cfg.evidence_error_factor * thr else Level.WARN if abs(m) >= thr \
                else Level.OK
            clear &= abs(m) < cfg.clear_fraction * thr
            if lvl > worst or (np.isnan(self.value) and lvl == worst):
                worst, self.value, self.window = lvl, m, h
        if worst > self.level or clear:
            self.level = worst  # raised at once (the window is the persistence), cleared below clear_fraction
        return self.level


@dataclass
class _Joint:
    warn: _Latch = field(default_factory=_Latch)
    error: _Latch = field(default_factory=_Latch)
    step: _Step = field(default_factory=_Step)
    evidence: _Evidence = field(default_factory=_Evidence)
    last_checked: float | None = None
    report: JointReport | None = None

    @property
    def latched(self) -> Level:
        return Level.ERROR if self.error.active else Level.WARN if self.warn.active else Level.OK

    def judge_step(self, t: float, r: float, e: float, confidence: float, has_encoder: bool, step_warn: float,
                   step_error: float, cfg: MonitorConfig, jump: float | None = None, alarmed: bool = False) -> Level:
        """The step check of one frame (signed discrepancy ``r``, NaN without an estimate; encoder ``e``; the
        encoder's jump since the last frame if measured, see ``_Step.encoder``); its level."""
        if cfg.step_warn_deg is None or not has_encoder or step_warn >= np.radians(STEP_OFF):
            return self.step.level
        self.step.encoder(t, e, step_warn, cfg, jump, step_error)
        if not (np.isfinite(r) and confidence >= cfg.step_min_confidence):
            return self.step.level
        return self.step.step(t, r, step_warn, step_error, cfg, alarmed)

    def judge(self, t: float, d: float, check_warn: bool, check_error: bool, has_encoder: bool, start: float,
              warn: float, error: float, cfg: MonitorConfig) -> tuple[Level, str]:
        """One frame of this joint: its level and why (``unchecked``, ``stale``, ``no_encoder`` or ``checked``).
        The one place of the rules; :meth:`FaultMonitor.update` words the messages, ``offline.bags.tune_monitor``
        replays it joint by joint."""
        if not has_encoder:  # STALE whether or not the camera could check the joint: the encoder is what is missing
            last = self.last_checked if self.last_checked is not None else start
            if t - last > cfg.stale_after_s:
                return Level.STALE, "stale"
            return self.latched, "no_encoder" if check_warn or check_error else "unchecked"
        if not (check_warn or check_error):
            self.last_checked = t  # the joint was looked at: not stale, just not checkable
            return self.latched, "unchecked"  # a raised level stays raised (never raised here) until a check clears it
        if check_warn:
            self.warn.step(t, d, warn, cfg)
        if check_error:
            self.error.step(t, d, error, cfg)
        self.last_checked = t
        return self.latched, "checked"


class FaultMonitor:
    def __init__(self, config: MonitorConfig, equivalent=None):
        """``equivalent``: q -> the image twins of an estimate: one pose, a list of poses (None entries skipped) or
        None, e.g. ``RobotModel.image_twins``."""
        self.config = config
        self.equivalent = equivalent
        self.warn = np.radians(np.asarray(config.warn_deg, dtype=float))
        self.error = np.radians(np.asarray(config.error_deg, dtype=float))
        off = (STEP_OFF,) * len(config.joint_names)
        self.step_warn = np.radians(np.asarray(config.step_warn_deg or off, dtype=float))
        self.step_error = np.radians(np.asarray(config.step_error_deg or off, dtype=float))
        self.evidence_warn = np.radians(np.stack([np.asarray(config.evidence_short_warn_deg or off, dtype=float),
                                                  np.asarray(config.evidence_long_warn_deg or off, dtype=float)], 1))
        # per joint: neither absolute threshold can be exceeded (the camera's absolute check of it cannot fail)
        self.thresholds_off = np.asarray([w >= UNREACHABLE_DEG and e >= UNREACHABLE_DEG
                                          for w, e in zip(config.warn_deg, config.error_deg, strict=True)])
        self.reset()

    def other_checks(self, j: int) -> list[str]:
        """The checks besides the absolute thresholds that can raise joint ``j``: 'step', 'evidence'."""
        out = []
        if self.config.step_warn_deg is not None and self.step_warn[j] < np.radians(STEP_OFF):
            out.append("step")
        if (self.evidence_warn[j] < np.radians(STEP_OFF)).any():
            out.append("evidence")
        return out

    def reset(self) -> None:
        """Forget all state (e.g. when time jumps back)."""
        self._joints = [_Joint() for _ in self.config.joint_names]
        self._checks: deque[tuple[float, np.ndarray, np.ndarray]] = deque()  # (t, WARN checked, ERROR checked)
        self.last_t: float | None = None
        self._start: float | None = None

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self.config.joint_names

    def update(self, t: float, estimate, confidence, encoder=None, encoder_jump=None, seeded=None) -> list[JointReport]:
        """One frame at stamp ``t`` (s): estimate (dof,) rad, confidence (dof,) in [0, 1], encoder (dof,) or None.

        Encoder entries that are NaN (no value at this stamp) are not compared.  ``encoder_jump`` (dof,) rad: the
        encoder's largest jump since the previous frame on its full-rate stream (``EncoderBuffer.jumps``); None:
        the step check measures it on the frames' encoder values.  ``seeded`` (dof,) rad: the encoder-seeded fit's
        signed discrepancy (NaN or None: none), the evidence check's input.  A stamp before the previous one resets
        the monitor first.
        """
        cfg = self.config
        n = len(cfg.joint_names)
        t = float(t)
        if self.last_t is not None and t < self.last_t:
            self.reset()
        if self._start is None:
            self._start = t
        self.last_t = t
        est = np.asarray(estimate, dtype=float).reshape(n)
        conf = np.asarray(confidence, dtype=float).reshape(n)
        enc = np.full(n, np.nan) if encoder is None else np.asarray(encoder, dtype=float).reshape(n)
        jumps = [None] * n if encoder_jump is None else np.asarray(encoder_jump, dtype=float).reshape(n)
        sd = np.full(n, np.nan) if seeded is None else np.asarray(seeded, dtype=float).reshape(n)
        sd = np.where(np.isfinite(enc), sd, np.nan)
        # of the image twins, the one nearest the pose the image shows near the encoder (the seeded fit's, where there
        # is one): a large fault on one joint then stays on that joint instead of making a twin look nearer
        est, d = nearest_twin(est, enc, self.equivalent, ref=np.where(np.isfinite(sd), enc + sd, enc))
        signed = wrap_angle(est - enc)
        # the step check reads the seeded fit's discrepancy where there is one: it stays in the encoder's basin, so it
        # does not switch between the image twins as the blind estimate can
        signed = np.where(np.isfinite(sd), sd, signed)
        warn_ok = cfg.checkable(conf, cfg.warn_deg)
        error_ok = cfg.checkable(conf, cfg.error_deg)
        out = []
        checked_warn, checked_error = np.zeros(n, bool), np.zeros(n, bool)
        for j, name in enumerate(cfg.joint_names):
            st = self._joints[j]
            common = dict(encoder=enc[j], estimate=float(wrap_angle(est[j])), confidence=conf[j], warn=self.warn[j],
                          error=self.error[j])
            check_warn, check_error = (bool(np.isfinite(est[j]) and x) for x in (warn_ok[j], error_ok[j]))
            lvl, why = st.judge(t, d[j], check_warn, check_error, bool(np.isfinite(enc[j])), self._start,
                                self.warn[j], self.error[j], cfg)
            alarmed = lvl in (Level.WARN, Level.ERROR) or st.evidence.level in (Level.WARN, Level.ERROR)
            step_lvl = st.judge_step(t, signed[j], enc[j], conf[j], bool(np.isfinite(enc[j])), self.step_warn[j],
                                     self.step_error[j], cfg, jumps[j], alarmed)
            ev_lvl = st.evidence.add(t, sd[j], self._start, tuple(self.evidence_warn[j]), cfg)
            common.update(step=st.step.value, step_level=step_lvl, step_event=st.step.event, seeded=sd[j],
                          evidence=st.evidence.value, evidence_window=st.evidence.window, evidence_level=ev_lvl)
            has_enc = bool(np.isfinite(enc[j]))
            if why == "unchecked" and self.thresholds_off[j] and has_enc:
                # a check that cannot fail is no check: say so, and which checks do watch the joint
                others = self.other_checks(j)
                lvl = lvl if others else Level.STALE
                msg = (f"not checked by the camera at {np.degrees(d[j]):.1f} deg: its thresholds (WARN "
                       f"{cfg.warn_deg[j]:g}, ERROR {cfg.error_deg[j]:g} deg) cannot be exceeded; "
                       + (f"watched by the {' and '.join(others)} check{'s' if len(others) > 1 else ''} only"
                          if others else "no other check of this joint is on"))
                rep = JointReport(name, lvl, msg, discrepancy=d[j], checked=False, check=Check.THRESHOLDS_OFF,
                                  **common)
            elif why == "unchecked" and (has_enc or not self.thresholds_off[j]):
                msg = LOW_CONFIDENCE if lvl == Level.OK else f"{_message(lvl)}; {LOW_CONFIDENCE}: {HELD}"
                rep = JointReport(name, lvl, msg, discrepancy=d[j], checked=False, check=Check.LOW_CONFIDENCE,
                                  held=lvl != Level.OK, **common)
            elif why == "stale":
                last = st.last_checked if st.last_checked is not None else self._start
                rep = JointReport(name, lvl, f"no encoder value for {t - last:.1f} s (not compared)", checked=False,
                                  check=Check.STALE, **common)
            elif why in ("no_encoder", "unchecked"):
                msg = NOT_COMPARED if lvl == Level.OK else f"{_message(lvl)}; {HELD}: {NOT_COMPARED}"
                rep = JointReport(name, lvl, msg, checked=False, check=Check.NO_ENCODER, held=lvl != Level.OK,
                                  **common)
            else:
                check = Check.WARN_AND_ERROR if check_warn and check_error else \
                    Check.WARN_ONLY if check_warn else Check.ERROR_ONLY
                msg = _message(lvl) if check_warn else _message(lvl) + f"; {WARN_UNCHECKED}"
                rep = JointReport(name, lvl, msg, discrepancy=d[j], checked=True, check=check, **common)
                checked_warn[j], checked_error[j] = check_warn, check_error
            if rep.level in (Level.WARN, Level.ERROR):
                rep = replace(rep, raised_by=RaisedBy.CAMERA)
            # a message that leads with the step or evidence check's alarm does not go on to say that the encoder
            # agrees with the camera: the absolute thresholds were not exceeded, which is all that part means
            tail = rep.message
            if tail.startswith(_message(Level.OK)):
                tail = f"{WITHIN} ({np.degrees(d[j]):.1f} deg)" + tail[len(_message(Level.OK)):]
            if combined(rep.level, step_lvl) != rep.level:  # the step check decides the level
                rep = replace(rep, level=step_lvl, message=_step_message(step_lvl, st.step) + "; " + tail,
                              raised_by=RaisedBy.ENCODER_JUMP if st.step.alone else RaisedBy.STEP)
            if combined(rep.level, ev_lvl) != rep.level:  # the evidence over time decides the level
                rep = replace(rep, level=ev_lvl, message=_evidence_message(ev_lvl, st.evidence) + "; " + tail,
                              raised_by=RaisedBy.EVIDENCE)
            st.report = rep
            out.append(rep)
        self._checks.append((t, checked_warn, checked_error))
        while self._checks and self._checks[0][0] <= t - cfg.coverage_window_s:
            self._checks.popleft()
        return out

    def coverage(self) -> tuple[np.ndarray, np.ndarray]:
        """Per joint, the share of the updates of the last ``coverage_window_s`` that compared the estimate with the
        encoder against the WARN / the ERROR threshold (NaN before the first update): how much of the time the
        camera actually watches each joint."""
        if not self._checks:
            nan = np.full(len(self.config.joint_names), np.nan)
            return nan, nan.copy()
        w = np.mean([c[1] for c in self._checks], axis=0)
        e = np.mean([c[2] for c in self._checks], axis=0)
        return w, e

    def reports(self) -> list[JointReport]:
        """The reports of the last update (STALE "no estimate yet" before the first)."""
        return [st.report if st.report is not None else JointReport(name, Level.STALE, "no estimate yet")
                for name, st in zip(self.config.joint_names, self._joints, strict=True)]

    def levels(self) -> list[Level]:
        return [r.level for r in self.reports()]


def nearest_twin(est: np.ndarray, enc: np.ndarray, equivalent=None, ref=None) -> tuple[np.ndarray, np.ndarray]:
    """Of the estimate (dof,) and its image twins (``equivalent(est)``) the one nearest ``ref`` (dof,; default the
    encoder), and its per-joint discrepancies from the encoder ``|wrap(twin - encoder)|``.  The monitor's ``ref`` is
    the encoder-seeded fit's pose: the image's own reading near the encoder, so that the choice rests on the image
    (a fault moves the seeded fit away from the encoder on the faulty joint only), not on the encoder alone.

    The sum of the discrepancies over the joints that some twin changes (and that have an encoder value)
    decides: a fault on another joint adds the same to every candidate, and a twin moves the joints it
    changes by tens of degrees, so a fault on one of them does not make the twin nearer.  (Not the largest
    discrepancy: a wrist read badly would then decide, equal for the estimate and its shoulder twin, and a
    shoulder twin would be missed.)"""
    d = np.abs(wrap_angle(est - enc))
    if equivalent is None or not np.isfinite(enc).any() or not np.all(np.isfinite(est)):
        return est, d
    twins = equivalent(est)
    if twins is None:
        return est, d
    if isinstance(twins, np.ndarray) and twins.ndim == 1:
        twins = [twins]
    twins = [np.asarray(tw, dtype=float).reshape(est.shape) for tw in twins if tw is not None]
    if not twins:
        return est, d
    ref = enc if ref is None else np.where(np.isfinite(ref), ref, enc)
    moved = np.any([np.abs(wrap_angle(tw - est)) > 1e-9 for tw in twins], axis=0) & np.isfinite(ref)
    if not moved.any():
        return est, d
    best, best_r = est, np.abs(wrap_angle(est - ref))
    for tw in twins:
        r = np.abs(wrap_angle(tw - ref))
        if r[moved].sum() < best_r[moved].sum():
            best, best_r = tw, r
    return best, np.abs(wrap_angle(best - enc))


def combined(level: Level, step_level: Level) -> Level:
    """A joint's level from its absolute checks' and its step check's: the worse, but STALE stays STALE."""
    return level if level == Level.STALE else max(level, step_level)


def _step_message(level: Level, step: _Step) -> str:
    if step.alone:
        return (f"encoder jumped {np.degrees(step.enc_jump):+.1f} deg between two samples (no arm moves like that; "
                f"step check, WARN: {JUMP_ONLY})")
    what = "possible encoder fault" if level == Level.ERROR else "WARN"
    return (f"encoder jumped {np.degrees(step.enc_jump):+.1f} deg and the camera did not follow: the discrepancy "
            f"changed {np.degrees(step.event[3]):.1f} deg (step check, {what}; "
            f"{np.degrees(step.value):.1f} deg from before the jump now)")


def _evidence_message(level: Level, ev: _Evidence) -> str:
    what = "possible encoder fault" if level == Level.ERROR else "WARN"
    return (f"the camera sees this joint {np.degrees(ev.value):+.1f} deg from the encoder over the last "
            f"{ev.window:g} s (evidence check, {what})")


def _message(level: Level) -> str:
    return {Level.OK: "encoder agrees with the camera",
            Level.WARN: "encoder disagrees with the camera (WARN threshold exceeded)",
            Level.ERROR: "encoder disagrees with the camera (ERROR threshold exceeded): possible encoder fault"}[level]


class RateMeter:
    """Events per second over a sliding window (arrival times on one clock)."""

    def __init__(self, window_s: float = 2.0):
        self.window_s = window_s
        self._t: deque[float] = deque()
        self.count = 0

    def tick(self, now: float) -> None:
        self.count += 1
        self._t.append(now)
        self._trim(now)

    def _trim(self, now: float) -> None:
        while self._t and now - self._t[0] > self.window_s:
            self._t.popleft()

    def rate(self, now: float) -> float:
        self._trim(now)
        if len(self._t) < 2:
            return 0.0
        span = max(now - self._t[0], self._t[-1] - self._t[0])
        return (len(self._t) - 1) / span if span > 0 else 0.0


class Window:
    """The last ``size`` values of a quantity, with percentiles."""

    def __init__(self, size: int = 300):
        self._v: deque[float] = deque(maxlen=size)

    def add(self, v: float) -> None:
        self._v.append(float(v))

    def __len__(self) -> int:
        return len(self._v)

    def percentile(self, p: float) -> float:
        return float(np.percentile(np.fromiter(self._v, float), p)) if self._v else float("nan")

    @property
    def last(self) -> float:
        return self._v[-1] if self._v else float("nan")
