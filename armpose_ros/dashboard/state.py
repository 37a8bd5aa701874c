"""What the dashboard shows, without ROS: the estimator's diagnostics read into per-joint and pipeline views, the
alarm log with durations, the discrepancy history, and whether the estimator is there at all.

Everything is read from the statuses' key-values (``check``, ``discrepancy (deg)``, ``state``, ...: see
docs/node.md), never from their human messages, which are only shown (as text).  A status is given as a
:class:`Status` (the ROS node converts ``diagnostic_msgs/DiagnosticStatus``; ``level`` may be the message's byte).
Times are wall-clock seconds (``time.time()``) as the caller passes them.  Thread-safe: the ROS callbacks write,
the web server reads.
"""
from __future__ import annotations

import math
import threading
from collections import deque
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field

LEVEL_NAMES = {0: "OK", 1: "WARN", 2: "ERROR", 3: "STALE"}
# the ``check`` key's values (armpose_ros.monitor.Check) under which a level means the camera compared the joint
CHECKED = ("warn_and_error", "warn_only", "error_only")
NOT_CHECKED_TEXT = {"low_confidence": "cannot be checked now (low confidence)",
                    "thresholds_off": "not checked by the camera at any size (thresholds off)",
                    "no_encoder": "not compared (no encoder value at this image)",
                    "stale": "cannot be checked now (stale)"}


def level_of(raw) -> int:
    """A DiagnosticStatus level as an int: the message's byte (``bytes([1])``), an int, or its name."""
    if isinstance(raw, bytes | bytearray):
        return raw[0] if raw else 3
    if isinstance(raw, str):
        return {v: k for k, v in LEVEL_NAMES.items()}.get(raw.upper(), 3)
    return int(raw)


@dataclass
class Status:
    name: str
    level: int
    message: str = ""
    hardware_id: str = ""
    values: dict[str, str] = field(default_factory=dict)

    @classmethod
    def of(cls, name: str, level, message: str = "", hardware_id: str = "",
           values: Mapping[str, str] | Iterable[tuple[str, str]] = ()) -> Status:
        return cls(str(name), level_of(level), str(message), str(hardware_id), dict(values))


def _float(values: Mapping[str, str], key: str) -> float | None:
    v = values.get(key)
    try:
        f = float(v)
    except (TypeError, ValueError):
        return None
    return f if math.isfinite(f) else None


def _prefixed(values: Mapping[str, str], prefix: str, suffix: str) -> float | None:
    """The value of the one key that starts with ``prefix`` and ends with ``suffix`` (the coverage keys name their
    window: ``checked at WARN, last 10 s (%)``)."""
    key = next((k for k in values if k.startswith(prefix) and k.endswith(suffix)), None)
    return None if key is None else _float(values, key)


def joint_view(joint: str, st: Status) -> dict:
    """One joint's row: the figures (deg, %, s; None where the status has none) and how to show its level.

    ``display`` is the level as the page shows it: a joint whose level is OK but that the camera did not compare
    (``check`` low_confidence, no_encoder, stale) is ``UNCHECKED``, never OK."""
    v = st.values
    level = LEVEL_NAMES.get(st.level, "STALE")
    check = v.get("check", "")
    if level == "OK" and check not in CHECKED:
        display, note = "UNCHECKED", NOT_CHECKED_TEXT.get(check, "cannot be checked now")
    else:
        display = level
        note = {"error_only": "ERROR threshold only", "warn_only": "WARN threshold only",
                "low_confidence": "cannot be checked now",
                "no_encoder": "not compared"}.get(check, "")
        if v.get("held") == "true":
            note = (note + "; " if note else "") + "level held (cannot be checked now)"
    conf = _float(v, "confidence")
    return {
        "joint": joint, "level": level, "display": display, "note": note, "message": st.message,
        "check": check, "raised_by": v.get("raised by", ""), "held": v.get("held") == "true",
        "encoder_deg": _float(v, "encoder (deg)"), "estimate_deg": _float(v, "estimate (deg)"),
        "discrepancy_deg": _float(v, "discrepancy (deg)"),
        "warn_deg": _float(v, "warn threshold (deg)"), "error_deg": _float(v, "error threshold (deg)"),
        "confidence_pct": None if conf is None else 100.0 * conf,
        "min_confidence_pct": None if _float(v, "min confidence") is None else 100.0 * _float(v, "min confidence"),
        "coverage_warn_pct": _prefixed(v, "checked at WARN", "(%)"),
        "coverage_error_pct": _prefixed(v, "checked at ERROR", "(%)"),
        "image_stamp_s": _float(v, "image stamp (s)"),
    }


PIPELINE_FIGURES = {  # page field <- pipeline key
    "image_rate_hz": "image rate (Hz)", "joint_states_rate_hz": "joint_states rate (Hz)",
    "processing_rate_hz": "processing rate (Hz)", "latency_p50_ms": "latency p50 (ms)",
    "latency_p99_ms": "latency p99 (ms)", "latency_last_ms": "latency last (ms)",
    "frames_processed": "frames processed", "frames_dropped": "frames dropped (busy)",
    "frames_lost": "frames lost in transport", "images_rejected": "images rejected",
    "frames_not_compared": "frames not compared", "last_image_stamp_s": "last image stamp (s)",
}


def pipeline_view(st: Status) -> dict:
    v = st.values
    out = {"level": LEVEL_NAMES.get(st.level, "STALE"), "state": v.get("state", ""), "message": st.message,
           "model": v.get("model", ""), "image_topic": v.get("image topic", ""),
           "joint_states_topic": v.get("joint_states topic", ""), "scheduling": v.get("scheduling", ""),
           "problems": {k[len("problem: "):]: val for k, val in v.items() if k.startswith("problem: ")}}
    out.update({f: _float(v, k) for f, k in PIPELINE_FIGURES.items()})
    return out


@dataclass
class Alarm:
    """One alarm: from the first status at WARN or above to the first below (or STALE: the check stopped)."""

    id: int
    joint: str
    level: str  # the highest level it reached
    message: str  # the message at its onset, then at its highest level
    start: float
    end: float | None = None
    end_reason: str = ""

    def as_dict(self, now: float) -> dict:
        return {"id": self.id, "joint": self.joint, "level": self.level, "message": self.message, "start": self.start,
                "end": self.end, "active": self.end is None, "end_reason": self.end_reason,
                "duration_s": (self.end if self.end is not None else now) - self.start}


class AlarmLog:
    """Alarms per joint (and the pipeline), with how long each lasted; the newest ``size`` are kept."""

    RANK = {"OK": 0, "WARN": 1, "ERROR": 2}

    def __init__(self, size: int = 500):
        self._alarms: deque[Alarm] = deque(maxlen=max(1, int(size)))
        self._open: dict[str, Alarm] = {}
        self._next = 1

    def update(self, joint: str, level: str, message: str, now: float) -> None:
        cur = self._open.get(joint)
        if level in ("WARN", "ERROR"):
            if cur is None:
                cur = Alarm(self._next, joint, level, message, now)
                self._next += 1
                self._alarms.append(cur)
                self._open[joint] = cur
            elif self.RANK[level] > self.RANK[cur.level]:
                cur.level, cur.message = level, message
        elif cur is not None:
            cur.end = now
            cur.end_reason = "stale: no longer checked" if level == "STALE" else "cleared"
            del self._open[joint]

    def close_all(self, now: float, reason: str) -> None:
        for a in self._open.values():
            a.end, a.end_reason = now, reason
        self._open.clear()

    def entries(self, now: float) -> list[dict]:
        """Newest first."""
        return [a.as_dict(now) for a in reversed(self._alarms)]


class History:
    """Per joint: (time, |discrepancy| deg, WARN deg, ERROR deg) of the last ``seconds``."""

    def __init__(self, seconds: float = 600.0):
        self.seconds = float(seconds)
        self._d: dict[str, deque] = {}

    def add(self, joint: str, t: float, discrepancy, warn, error) -> None:
        q = self._d.setdefault(joint, deque())
        q.append((t, None if discrepancy is None else abs(discrepancy), warn, error))
        while q and q[0][0] < t - self.seconds:
            q.popleft()

    def window(self, seconds: float, now: float) -> dict[str, list[tuple]]:
        since = now - min(float(seconds), self.seconds)
        return {j: [p for p in q if p[0] >= since] for j, q in self._d.items()}


class DashboardState:
    """The estimator as the page sees it.  ``update(statuses, now)`` takes one DiagnosticArray's statuses (those
    of other nodes are ignored); ``snapshot(now)`` is what is pushed to the page."""

    def __init__(self, estimator_name: str = "armpose_estimator", *, history_s: float = 600.0,
                 alarm_log_size: int = 500, estimator_timeout_s: float = 3.0, image_timeout_s: float = 2.0):
        self.prefix = f"{estimator_name}: "
        self.estimator_name = estimator_name
        self.estimator_timeout_s = float(estimator_timeout_s)
        self.image_timeout_s = float(image_timeout_s)
        self.history = History(history_s)
        self.alarms = AlarmLog(alarm_log_size)
        self.joints: dict[str, dict] = {}
        self.pipeline: dict | None = None
        self.last_diagnostics: float | None = None
        self.last_image: float | None = None
        self.estimator_present: bool | None = None  # None: not known (no graph information)
        self.updates = 0
        self._lock = threading.Lock()

    def update(self, statuses: Iterable[Status], now: float) -> bool:
        """Read the estimator's statuses; True when there were any."""
        mine = [s for s in statuses if s.name.startswith(self.prefix)]
        if not mine:
            return False
        with self._lock:
            self.last_diagnostics = now
            self.updates += 1
            for s in mine:
                part = s.name[len(self.prefix):]
                if part == "pipeline":
                    self.pipeline = pipeline_view(s)
                    self.alarms.update("pipeline", self.pipeline["level"], s.message, now)
                    continue
                jv = joint_view(part, s)
                self.joints[part] = jv
                self.history.add(part, now, jv["discrepancy_deg"], jv["warn_deg"], jv["error_deg"])
                self.alarms.update(part, jv["level"], s.message, now)
        return True

    def image_arrived(self, now: float) -> None:
        with self._lock:
            self.last_image = now

    def set_estimator_present(self, present: bool | None) -> None:
        with self._lock:
            self.estimator_present = present

    def banner(self, now: float) -> str:
        """Why the page cannot show the present state ('' when it can)."""
        name = self.estimator_name
        if self.last_diagnostics is None:
            return f"waiting for the estimator: no diagnostics from {name} received yet"
        age = now - self.last_diagnostics
        if self.estimator_present is False:
            return f"the estimator {name} is gone: its /diagnostics publisher left {age:.1f} s after the last status"
        if age > self.estimator_timeout_s:
            return f"the estimator {name} is gone or stalled: no diagnostics for {age:.1f} s"
        p = self.pipeline or {}
        if p.get("state") in ("not_estimating", "no_images"):
            return f"the estimator is not estimating: {p.get('message', '')}"
        return ""

    def snapshot(self, now: float, alarms: bool = True) -> dict:
        with self._lock:
            gone = self.last_diagnostics is None or now - self.last_diagnostics > self.estimator_timeout_s \
                or self.estimator_present is False
            if gone:  # what the page last saw is not the present: an open alarm ends here
                self.alarms.close_all(now if self.last_diagnostics is None else self.last_diagnostics,
                                      "estimator gone")
            out = {
                "type": "state", "now": now, "updates": self.updates, "t": self.last_diagnostics,
                "banner": self.banner(now), "estimator": self.estimator_name, "estimator_gone": gone,
                "diagnostics_age_s": None if self.last_diagnostics is None else now - self.last_diagnostics,
                "image_age_s": None if self.last_image is None else now - self.last_image,
                "image_stale": self.last_image is None or now - self.last_image > self.image_timeout_s,
                "joints": [dict(j) for j in self.joints.values()], "pipeline": self.pipeline,
            }
            if alarms:
                out["alarms"] = self.alarms.entries(now)
            return out

    def history_window(self, seconds: float, now: float) -> dict:
        with self._lock:
            return {"type": "history", "now": now, "seconds": min(float(seconds), self.history.seconds),
                    "joints": self.history.window(seconds, now)}
