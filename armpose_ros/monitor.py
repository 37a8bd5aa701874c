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
  level and its timers; after ``stale_after_s`` without a comparison it is STALE;
* **image twins**: poses the camera cannot tell apart (``equivalent``, e.g.
  ``RobotModel.image_twins``: the spherical wrist's flip, joint 4 + 180 deg, joint 5
  negated, joint 6 + 180 deg, which puts the flange and the tool at the same place,
  and the shoulder's near-twin, joint 1 + 180 deg, joint 2 -> -180 - joint 2, joint 3
  negated, which a single image with link 1 hidden reads either way) are equally
  good readings of the image, so the encoder is compared with the twin nearest to
  it; the reported estimate is that twin.  A fault that put the encoder exactly on
  a twin would go unseen (it moves three joints by tens of degrees at once).

Times are the image stamps (seconds), so replays at any speed behave the same.
Levels use diagnostic_msgs' numbering (OK 0, WARN 1, ERROR 2, STALE 3).
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
from scipy.special import erf, erfinv

from .fitting import DEFAULT_ANGLE_TOLERANCE
from .kinematics import wrap_angle


class Level(IntEnum):
    OK = 0
    WARN = 1
    ERROR = 2
    STALE = 3


LOW_CONFIDENCE = "cannot be checked now (low confidence)"
WARN_UNCHECKED = "ERROR threshold only (too vague for WARN)"
HELD = "level held until a check clears it"
COVERAGE_WINDOW_S = 10.0


@dataclass(frozen=True)
class MonitorConfig:
    joint_names: tuple[str, ...]
    warn_deg: tuple[float, ...]
    error_deg: tuple[float, ...]
    persistence_s: float = 0.5
    clear_fraction: float = 0.7
    clear_time_s: float = 1.0
    min_confidence: float = 0.99  # required P(|estimate error| < threshold) to check a threshold
    stale_after_s: float = 2.0
    confidence_tolerance_deg: float = float(np.degrees(DEFAULT_ANGLE_TOLERANCE))  # confidence = P(|error| < this)
    coverage_window_s: float = COVERAGE_WINDOW_S  # FaultMonitor.coverage: share of the frames this long checked

    def __post_init__(self):
        n = len(self.joint_names)
        for key in ("warn_deg", "error_deg"):
            v = getattr(self, key)
            if len(v) != n:
                raise ValueError(f"{key} needs {n} values (one per joint {list(self.joint_names)}), got {len(v)}")
            if not all(np.isfinite(x) and x > 0 for x in v):
                raise ValueError(f"{key} must be positive, got {list(v)}")
        if any(w >= e for w, e in zip(self.warn_deg, self.error_deg, strict=True)):
            raise ValueError(f"each WARN threshold must be below its ERROR threshold: warn {list(self.warn_deg)}, "
                             f"error {list(self.error_deg)}")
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
        >= min_confidence, for a Gaussian error."""
        c = np.clip(np.nan_to_num(np.asarray(confidence, dtype=float), nan=0.0), 0.0, 1.0)
        p = erf(np.asarray(threshold_deg, dtype=float) / self.confidence_tolerance_deg * erfinv(c))
        return np.where(c >= 1.0, True, p >= self.min_confidence)


@dataclass(frozen=True)
class JointReport:
    """One joint's state after an update; angles in radians (the node converts to degrees)."""

    name: str
    level: Level
    message: str
    encoder: float = np.nan
    estimate: float = np.nan
    discrepancy: float = np.nan  # |wrapped difference|
    confidence: float = np.nan
    warn: float = np.nan
    error: float = np.nan
    checked: bool = False  # compared in the last update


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
class _Joint:
    warn: _Latch = field(default_factory=_Latch)
    error: _Latch = field(default_factory=_Latch)
    last_checked: float | None = None
    report: JointReport | None = None

    @property
    def latched(self) -> Level:
        return Level.ERROR if self.error.active else Level.WARN if self.warn.active else Level.OK

    def judge(self, t: float, d: float, check_warn: bool, check_error: bool, has_encoder: bool, start: float,
              warn: float, error: float, cfg: MonitorConfig) -> tuple[Level, str]:
        """One frame of this joint: its level and why (``unchecked``, ``stale``, ``no_encoder`` or ``checked``).
        The one place of the rules; :meth:`FaultMonitor.update` words the messages, ``training.tune_monitor``
        replays it joint by joint."""
        if not (check_warn or check_error):
            self.last_checked = t  # the joint was looked at: not stale, just not checkable
            return self.latched, "unchecked"  # a raised level stays raised (never raised here) until a check clears it
        if not has_encoder:
            last = self.last_checked if self.last_checked is not None else start
            return (Level.STALE, "stale") if t - last > cfg.stale_after_s else (self.latched, "no_encoder")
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
        self.reset()

    def reset(self) -> None:
        """Forget all state (e.g. when time jumps back)."""
        self._joints = [_Joint() for _ in self.config.joint_names]
        self._checks: deque[tuple[float, np.ndarray, np.ndarray]] = deque()  # (t, WARN checked, ERROR checked)
        self.last_t: float | None = None
        self._start: float | None = None

    @property
    def joint_names(self) -> tuple[str, ...]:
        return self.config.joint_names

    def update(self, t: float, estimate, confidence, encoder=None) -> list[JointReport]:
        """One frame at stamp ``t`` (s): estimate (dof,) rad, confidence (dof,) in [0, 1], encoder (dof,) or None.

        Encoder entries that are NaN (no value at this stamp) are not compared.  A
        stamp before the previous one resets the monitor first.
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
        est, d = nearest_twin(est, enc, self.equivalent)
        warn_ok = cfg.checkable(conf, cfg.warn_deg)
        error_ok = cfg.checkable(conf, cfg.error_deg)
        out = []
        checked_warn, checked_error = np.zeros(n, bool), np.zeros(n, bool)
        for j, name in enumerate(cfg.joint_names):
            st = self._joints[j]
            common = dict(encoder=enc[j], estimate=est[j], confidence=conf[j], warn=self.warn[j], error=self.error[j])
            check_warn, check_error = (bool(np.isfinite(est[j]) and x) for x in (warn_ok[j], error_ok[j]))
            lvl, why = st.judge(t, d[j], check_warn, check_error, bool(np.isfinite(enc[j])), self._start,
                                self.warn[j], self.error[j], cfg)
            if why == "unchecked":
                msg = LOW_CONFIDENCE if lvl == Level.OK else f"{_message(lvl)}; {LOW_CONFIDENCE}: {HELD}"
                rep = JointReport(name, lvl, msg, discrepancy=d[j], checked=False, **common)
            elif why == "stale":
                last = st.last_checked if st.last_checked is not None else self._start
                rep = JointReport(name, lvl, f"no encoder value for {t - last:.1f} s (not compared)", checked=False,
                                  **common)
            elif why == "no_encoder":
                rep = JointReport(name, lvl, _message(lvl) + "; no encoder value at this image (not compared)",
                                  checked=False, **common)
            else:
                msg = _message(lvl) if check_warn else _message(lvl) + f"; {WARN_UNCHECKED}"
                rep = JointReport(name, lvl, msg, discrepancy=d[j], checked=True, **common)
                checked_warn[j], checked_error[j] = check_warn, True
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


def nearest_twin(est: np.ndarray, enc: np.ndarray, equivalent=None) -> tuple[np.ndarray, np.ndarray]:
    """Of the estimate (dof,) and its image twins (``equivalent(est)``) the one nearest the encoder (dof,),
    and its per-joint discrepancies ``|wrap(twin - encoder)|``.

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
    moved = np.any([np.abs(wrap_angle(tw - est)) > 1e-9 for tw in twins], axis=0) & np.isfinite(enc)
    if not moved.any():
        return est, d
    best, best_d = est, d
    for tw in twins:
        dt = np.abs(wrap_angle(tw - enc))
        if dt[moved].sum() < best_d[moved].sum():
            best, best_d = tw, dt
    return best, best_d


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
