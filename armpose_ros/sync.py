"""Encoder positions at an image's stamp: a short, time-ordered buffer of joint states.

Pure Python + numpy, no rclpy.  The node feeds it every ``sensor_msgs/JointState``
(stamp in seconds, names, positions) and asks it for the positions at each
image's ``header.stamp``: never by arrival time.  Samples at most
``tolerance_s`` from the image stamp are used, interpolated linearly between the
samples on both sides when there are, the nearest one otherwise (no
extrapolation).  Each joint is looked up on its own, so split publishers and a
bad value in one joint do not blind the others.

:meth:`EncoderBuffer.jumps` gives the fault monitor's step check the encoder's own jumps between two
image stamps, measured on the encoder's full-rate stream (:func:`encoder_jumps`): between frames an
arm that accelerates moves away from any constant-velocity prediction by a degree or two, between
two 100 Hz samples by hundredths of a degree; an encoder offset is a jump at any rate.

Bad input never raises: :meth:`EncoderBuffer.add` returns the problems it saw
(zero stamps, stamps going backwards, NaN/inf, missing or duplicate names,
length mismatches) as human-readable strings, and keeps what is usable.
"""
from __future__ import annotations

import bisect
from collections import Counter
from dataclasses import dataclass

import numpy as np

from .kinematics import wrap_angle


class Reason(str):
    """A problem's message that carries its kind (``.reason``, a tag of :data:`armpose_ros.inputs.REJECTIONS`);
    compares and prints as the message."""

    reason: str

    def __new__(cls, reason: str, message: str):
        s = super().__new__(cls, message)
        s.reason = reason
        return s


JUMP_HISTORY = 3  # increments whose median velocity predicts the next one
JUMP_MAX_GAP_S = 0.1  # no prediction across a longer gap between samples (a dropout's return is no jump)


def encoder_jumps(T, Q, t0: float, t1: float, max_gap_s: float = JUMP_MAX_GAP_S) -> np.ndarray:
    """Per joint, the largest (by size) signed jump of the encoder samples stamped in ``(t0, t1]``: an increment's
    distance from the constant-velocity prediction (the median velocity of the ``JUMP_HISTORY`` increments before
    it, so that one jump does not make the next increment look like one back).  ``T`` (k,) s ascending, ``Q``
    (k, dof) rad, NaN where a sample has no value for a joint.  0 where nothing jumped or nothing can be
    predicted (too few samples, or a gap over ``max_gap_s``)."""
    T = np.asarray(T, dtype=float)
    Q = np.asarray(Q, dtype=float).reshape(len(T), -1)
    # only the samples in (t0, t1] and the increments before them that predict the first one
    lo = max(0, int(np.searchsorted(T, t0, side="right")) - JUMP_HISTORY - 1)
    hi = int(np.searchsorted(T, t1, side="right"))
    T, Q = T[lo:hi], Q[lo:hi]
    if np.isfinite(Q).all():  # the usual case: every sample has every joint, one pass for all
        return _jumps(T, Q, t0, t1, max_gap_s)
    out = np.zeros(Q.shape[1])
    for j in range(Q.shape[1]):
        ok = np.isfinite(Q[:, j])
        out[j] = _jumps(T[ok], Q[ok, j:j + 1], t0, t1, max_gap_s)[0]
    return out


def _jumps(t: np.ndarray, q: np.ndarray, t0: float, t1: float, max_gap_s: float) -> np.ndarray:
    """encoder_jumps for samples (k,) x (k, dof) without NaN."""
    out = np.zeros(q.shape[1])
    if len(t) < JUMP_HISTORY + 2:
        return out
    dt = np.diff(t)
    dq = wrap_angle(np.diff(q, axis=0))
    good = (dt > 0) & (dt <= max_gap_s)
    v = dq / np.where(good, dt, np.nan)[:, None]
    # increment i (i >= JUMP_HISTORY) against the median velocity of increments i-3 .. i-1
    i = np.arange(JUMP_HISTORY, len(dt))
    usable = good[i] & (t[i + 1] > t0) & (t[i + 1] <= t1)
    for k in range(1, JUMP_HISTORY + 1):
        usable &= good[i - k]
    if not usable.any():
        return out
    i = i[usable]
    prev = np.stack([v[i - k] for k in range(1, JUMP_HISTORY + 1)])  # (3, n, dof)
    jump = dq[i] - np.median(prev, axis=0) * dt[i][:, None]
    return jump[np.argmax(np.abs(jump), axis=0), np.arange(q.shape[1])]


@dataclass(frozen=True)
class EncoderLookup:
    """Encoder positions at one stamp, in the robot's joint order; NaN where none is usable."""

    positions: np.ndarray  # (dof,) rad
    valid: np.ndarray  # (dof,) bool
    reason: str = ""  # why some joints have no value ("" when all do)

    @property
    def any(self) -> bool:
        return bool(self.valid.any())

    @property
    def all(self) -> bool:
        return bool(self.valid.all())


class EncoderBuffer:
    """Joint-state samples of the last ``history_s`` seconds (by stamp), looked up by stamp.

    ``joint_names`` are the robot's joints (the model's order); ``encoder_names``
    (same length, optional) are the names the encoder publisher uses for them.
    Extra joints in a message are ignored.
    """

    def __init__(self, joint_names, encoder_names=None, tolerance_s: float = 0.05, history_s: float = 2.0,
                 stale_after_s: float = 1.0, jump_reset_s: float = 1.0, missing_after_s: float = 0.5):
        self.joint_names = list(joint_names)
        self.encoder_names = list(encoder_names) if encoder_names else list(self.joint_names)
        if len(self.encoder_names) != len(self.joint_names):
            raise ValueError(f"encoder joint names {self.encoder_names} do not map the "
                             f"{len(self.joint_names)} joints {self.joint_names}")
        if len(set(self.encoder_names)) != len(self.encoder_names):
            raise ValueError(f"encoder joint names must be unique, got {self.encoder_names}")
        if tolerance_s < 0 or history_s <= 0:
            raise ValueError("tolerance_s must be >= 0 and history_s > 0")
        self.index = {n: i for i, n in enumerate(self.encoder_names)}
        self.tolerance_s = float(tolerance_s)
        self.history_s = max(float(history_s), 2.0 * self.tolerance_s)
        self.stale_after_s = float(stale_after_s)
        self.jump_reset_s = float(jump_reset_s)
        self.missing_after_s = float(missing_after_s)
        self.dof = len(self.joint_names)
        self.clear()
        self.last_arrival: float | None = None  # arrival time (caller's clock) of the last usable message
        self.received = 0
        self.rejected = 0

    def clear(self) -> None:
        self._t: list[float] = []
        self._q: list[np.ndarray] = []
        self._last_valid_t = np.full(self.dof, -np.inf)

    def __len__(self) -> int:
        return len(self._t)

    @property
    def newest_stamp(self) -> float | None:
        return self._t[-1] if self._t else None

    # --- input ----------------------------------------------------------------------------
    def add(self, stamp: float, names, positions, arrival: float | None = None) -> list[str]:
        """Store one JointState; returns the problems found (empty when all is well)."""
        self.received += 1
        problems: list[str] = []
        names = list(names)
        positions = list(positions)
        stamp = float(stamp)
        if stamp == 0.0:
            self.rejected += 1
            return [Reason("zero_stamp",
                           "joint_states header.stamp is zero (not set by the publisher); message ignored")]
        if not np.isfinite(stamp):
            self.rejected += 1
            return [Reason("nonfinite_stamp", f"joint_states header.stamp is {stamp}; message ignored")]
        if len(positions) != len(names):
            self.rejected += 1
            return [Reason("length_mismatch",
                           f"joint_states has {len(positions)} positions for {len(names)} names; message ignored")]
        q = np.full(self.dof, np.nan)
        counts = Counter(names)
        if names and not any(n in self.index for n in counts):
            self.rejected += 1
            shown = ", ".join(names[:8]) + (", ..." if len(names) > 8 else "")
            return [Reason("unknown_names", f"joint_states names ({shown}) include none of encoder_joint_names "
                                            f"({', '.join(self.encoder_names)}); message ignored: set the "
                                            "encoder_joint_names parameter to the publisher's names")]
        dup = sorted(n for n, c in counts.items() if c > 1 and n in self.index)
        if dup:
            problems.append(Reason("duplicate_names",
                                   f"duplicate joint name(s) in joint_states: {', '.join(dup)} (ignored)"))
        bad = []
        for n, p in zip(names, positions, strict=True):
            i = self.index.get(n)
            if i is None or n in dup:
                continue
            p = float(p)
            if np.isfinite(p):
                q[i] = p
            else:
                bad.append(f"{self.joint_names[i]}={p}")
        if bad:
            problems.append(Reason("nonfinite_position",
                                   f"non-finite joint_states position(s): {', '.join(bad)} (ignored)"))
        absent = [self.joint_names[i] for i, n in enumerate(self.encoder_names) if n not in counts]
        # a joint may come from another publisher: missing is a problem only when no message gave it
        # a value within missing_after_s (stamp time)
        absent = [a for a in absent if stamp - self._last_valid_t[self.joint_names.index(a)] > self.missing_after_s]
        if absent:
            wanted = [self.encoder_names[self.joint_names.index(a)] for a in absent]
            extra = [n for n in counts if n not in self.index]
            problems.append(Reason("missing_joints", f"joint_states lacks joint(s) {', '.join(absent)}"
                                   + ("" if wanted == absent else f" (named {', '.join(wanted)} there)")
                                   + (f"; it has {', '.join(extra)}: are these them? (parameter encoder_joint_names)"
                                      if extra else "")))
        if not np.isfinite(q).any():
            self.rejected += 1
            return problems or [Reason("nonfinite_position", "joint_states has no usable position")]
        if self._t and stamp < self._t[-1]:
            back = self._t[-1] - stamp
            if back > self.jump_reset_s:
                problems.append(Reason("clock_reset", f"joint_states stamp jumped back by {back:.3f} s (clock "
                                                      "reset?); encoder buffer cleared"))
                self.clear()
            else:
                self.rejected += 1
                problems.append(Reason("stamp_backwards",
                                       f"joint_states stamp went backwards by {back * 1e3:.1f} ms; message ignored"))
                return problems
        if self._t and stamp == self._t[-1]:
            merged = self._q[-1].copy()
            ok = np.isfinite(q)
            merged[ok] = q[ok]
            self._q[-1] = merged
        else:
            self._t.append(stamp)
            self._q.append(q)
        self._last_valid_t[np.isfinite(q)] = stamp
        # forget samples older than the history
        cut = bisect.bisect_left(self._t, stamp - self.history_s)
        if cut:
            del self._t[:cut]
            del self._q[:cut]
        if arrival is not None:
            self.last_arrival = float(arrival)
        return problems

    # --- lookup ---------------------------------------------------------------------------
    def lookup(self, stamp: float) -> EncoderLookup:
        """Positions at ``stamp`` from samples at most ``tolerance_s`` away; NaN where there are none."""
        nan = np.full(self.dof, np.nan)
        if not self._t:
            return EncoderLookup(nan, np.zeros(self.dof, bool), "no encoder data")
        tol = self.tolerance_s
        lo = bisect.bisect_left(self._t, stamp - tol)
        hi = bisect.bisect_right(self._t, stamp + tol)
        if lo >= hi:
            if stamp > self._t[-1]:
                why = f"newest encoder sample is {stamp - self._t[-1]:.3f} s older than the image"
            elif stamp < self._t[0]:
                why = f"oldest encoder sample is {self._t[0] - stamp:.3f} s newer than the image"
            else:
                why = "no encoder sample near the image stamp (gap in joint_states)"
            return EncoderLookup(nan, np.zeros(self.dof, bool), f"{why} (tolerance {tol:.3f} s)")
        T = np.asarray(self._t[lo:hi])
        Q = np.stack(self._q[lo:hi])
        out = nan.copy()
        before = T <= stamp
        for j in range(self.dof):
            ok = np.isfinite(Q[:, j])
            ib = np.flatnonzero(ok & before)
            ia = np.flatnonzero(ok & ~before)
            if ib.size and ia.size:
                k0, k1 = ib[-1], ia[0]
                t0, t1 = T[k0], T[k1]
                w = 0.0 if t1 == t0 else (stamp - t0) / (t1 - t0)
                out[j] = (1.0 - w) * Q[k0, j] + w * Q[k1, j]
            elif ib.size:
                out[j] = Q[ib[-1], j]
            elif ia.size:
                out[j] = Q[ia[0], j]
        valid = np.isfinite(out)
        reason = "" if valid.all() else (
            f"no valid encoder value within {tol:.3f} s for "
            + ", ".join(n for n, v in zip(self.joint_names, valid, strict=True) if not v))
        return EncoderLookup(out, valid, reason)

    def jumps(self, t0: float | None, t1: float) -> np.ndarray:
        """Per joint, the encoder's largest jump in ``(t0, t1]`` (see :func:`encoder_jumps`), in the robot's joint
        order; ``t0`` None: the last 0.1 s."""
        t0 = t1 - 0.1 if t0 is None else t0
        # slice the lists before stacking them (encoder_jumps would slice the arrays the same way)
        lo = max(0, bisect.bisect_right(self._t, t0) - JUMP_HISTORY - 1)
        hi = bisect.bisect_right(self._t, t1)
        if hi - lo < JUMP_HISTORY + 2:
            return np.zeros(self.dof)
        return encoder_jumps(self._t[lo:hi], np.stack(self._q[lo:hi]), t0, t1)

    # --- health ---------------------------------------------------------------------------
    def age(self, now: float) -> float:
        """Seconds since the last usable message arrived (inf if none yet); ``now`` on the caller's clock."""
        return np.inf if self.last_arrival is None else now - self.last_arrival

    def is_stale(self, now: float) -> bool:
        return self.age(now) > self.stale_after_s
