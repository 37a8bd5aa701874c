"""Bad input as data: every kind of rejected message, its latest reason, a count, and what the pipeline says.

Pure Python, no rclpy.  The node hands every problem it finds in an input (an image it cannot decode, a
joint_states message with NaN positions, a stamp that jumped back, ...) to :class:`InputLog` with its topic and
its *reason* (a short tag, the same for every message of that kind, e.g. ``image`` / ``unsupported_encoding``);
the log keeps, per (topic, reason), the count and the newest message, and says which are still going on.  From it
and the node's few clocks :func:`pipeline_state` words the pipeline status, and :func:`joint_stale` the joint
statuses while the node cannot compare, naming the specific reason instead of a bare "no data": a stream of
rejected images is not "no images", and joint_states with NaN positions are not "no encoder data".

``REJECTIONS`` lists every kind (docs/node.md's bad-input table has one row each; a test checks the table
against the node).
"""
from __future__ import annotations

import math
from dataclasses import dataclass
from enum import StrEnum

from .monitor import Level
from .sync import Reason  # noqa: F401  (the tagged message EncoderBuffer.add returns)


class PipelineState(StrEnum):
    """The pipeline status's ``state`` key (for programs; the message is for people)."""

    NOT_ESTIMATING = "not_estimating"
    STARTING = "starting"
    NO_IMAGES = "no_images"
    IMAGES_REJECTED = "images_rejected"
    NO_ENCODER = "no_encoder"
    ENCODER_REJECTED = "encoder_rejected"
    INPUT_PROBLEM = "input_problem"
    RUNNING = "running"


#: (topic, reason) -> what happens to such a message
REJECTIONS: dict[tuple[str, str], str] = {
    ("image", "unsupported_encoding"): "rejected",
    ("image", "bad_size"): "rejected",
    ("image", "size_mismatch"): "rejected",
    ("image", "bad_endianness"): "rejected",
    ("image", "bad_step"): "rejected",
    ("image", "short_data"): "rejected",
    ("image", "long_data"): "rejected",
    ("image", "zero_stamp"): "estimated, not compared",
    ("image", "stamp_backwards"): "estimated; the fault timers restart",
    ("joint_states", "zero_stamp"): "ignored",
    ("joint_states", "length_mismatch"): "ignored",
    ("joint_states", "unknown_names"): "ignored",
    ("joint_states", "missing_joints"): "the joints it has are used",
    ("joint_states", "duplicate_names"): "the duplicated joint is ignored",
    ("joint_states", "nonfinite_position"): "that joint is ignored",
    ("joint_states", "stamp_backwards"): "ignored",
    ("joint_states", "clock_reset"): "used; the encoder buffer is cleared",
    ("sync", "no_encoder_at_image"): "the image is estimated, not compared",
}


@dataclass
class Rejection:
    topic: str
    reason: str
    message: str  # the newest
    count: int  # since the node started
    first: float  # start of the current run of this kind (monotonic s)
    last: float  # the newest (monotonic s)

    def text(self) -> str:
        return f"{self.message} (x{self.count})" if self.count > 1 else self.message


class InputLog:
    """Per (topic, reason): the newest message, a count and the current run; active while one came within
    ``hold_s`` (``permanent`` topics, e.g. parameters, stay active)."""

    def __init__(self, hold_s: float = 5.0, permanent=("parameters",)):
        self.hold_s = float(hold_s)
        self.permanent = set(permanent)
        self._items: dict[tuple[str, str], Rejection] = {}

    def add(self, topic: str, reason: str, message: str, now: float) -> Rejection:
        key = (topic, reason)
        r = self._items.get(key)
        if r is None:
            r = self._items[key] = Rejection(topic, reason, message, 0, now, now)
        elif not self._is_active(r, r.last if now < r.last else now):
            r.first = now  # a new run of this kind
        r.message, r.count, r.last = message, r.count + 1, now
        return r

    def _is_active(self, r: Rejection, now: float) -> bool:
        return r.topic in self.permanent or now - r.last <= self.hold_s

    def active(self, now: float, topic: str | None = None) -> list[Rejection]:
        """The kinds seen within ``hold_s`` (of ``topic``), newest first."""
        out = [r for r in self._items.values() if self._is_active(r, now) and (topic is None or r.topic == topic)]
        return sorted(out, key=lambda r: -r.last)

    def all(self) -> list[Rejection]:
        return sorted(self._items.values(), key=lambda r: (r.topic, r.reason))

    def count(self, topic: str) -> int:
        return sum(r.count for r in self._items.values() if r.topic == topic)

    def key_values(self, now: float) -> list[tuple[str, str]]:
        """One ``rejected <topic>: <reason>`` key per kind ever seen (count, age of the newest, its message), and
        one ``problem: <topic>`` per topic with an active kind (its messages, newest first)."""
        kv = [(f"rejected {r.topic}: {r.reason}",
               f"{r.count}, last {max(0.0, now - r.last):.1f} s ago{'' if self._is_active(r, now) else ' (over)'}: "
               f"{r.message}") for r in self.all()]
        by_topic: dict[str, list[str]] = {}
        for r in self.active(now):
            by_topic.setdefault(r.topic, []).append(r.text())
        return kv + [(f"problem: {t}", "; ".join(msgs)) for t, msgs in by_topic.items()]


def _newest(log: InputLog, now: float, topic: str) -> Rejection | None:
    act = log.active(now, topic)
    return act[0] if act else None


def pipeline_state(*, now: float, log: InputLog, setup_error: str = "", warming: bool = False,
                   image_topic: str = "image", joint_topic: str = "joint_states", image_age: float | None = None,
                   usable_image_age: float | None = None, image_timeout_s: float = 2.0, enc_age: float = math.inf,
                   enc_stale: bool = False, processed: int = 0, rate_hz: float = 0.0,
                   image_rate_hz: float = 0.0) -> tuple[PipelineState, Level, str]:
    """(state, level, message) of the pipeline status.  Ages in seconds (None: never): ``image_age`` since the last
    image arrived, ``usable_image_age`` since the last one that could be used; ``enc_age`` since the last usable
    joint_states (inf: none yet)."""
    S = PipelineState
    if setup_error:
        return S.NOT_ESTIMATING, Level.ERROR, f"not estimating: {setup_error}"
    if warming:
        return S.STARTING, Level.STALE, ("starting: compiling the pose fit (once after an install, under a minute; "
                                         "loaded from numba's cache after)")
    if image_age is None or image_age > image_timeout_s:
        return S.NO_IMAGES, Level.STALE, (f"no image received yet on {image_topic}" if image_age is None
                                          else f"no images on {image_topic} for {image_age:.1f} s")
    bad_image = _newest(log, now, "image")
    if usable_image_age is None or usable_image_age > image_timeout_s:
        if bad_image is not None:  # images arrive, and are rejected: say why, not "no images"
            since = "yet" if usable_image_age is None else f"for {usable_image_age:.1f} s"
            return S.IMAGES_REJECTED, Level.ERROR, (f"images arrive on {image_topic} but none is usable {since}: "
                                                    f"{bad_image.text()}")
    bad_js = _newest(log, now, "joint_states")
    if enc_stale:
        never = not math.isfinite(enc_age)
        if bad_js is not None:  # joint_states arrive, and are rejected: the reason, not "no encoder data"
            since = "yet" if never else f"for {enc_age:.1f} s"
            return S.ENCODER_REJECTED, Level.WARN, (f"no usable encoder data on {joint_topic} {since}: "
                                                    f"{bad_js.text()}; estimating, not comparing")
        return S.NO_ENCODER, Level.WARN, (f"no encoder data on {joint_topic}"
                                          + (" yet" if never else f" for {enc_age:.1f} s")
                                          + ": estimating, not comparing")
    problems = log.active(now)
    if problems:
        msg = problems[0].text()
        others = sorted({r.topic for r in problems[1:]} - {problems[0].topic})
        if others:
            msg += f" (also: {', '.join(others)})"
        return S.INPUT_PROBLEM, Level.WARN, msg
    if processed == 0:
        return S.STARTING, Level.STALE, f"images arrive ({image_rate_hz:.1f} Hz), no frame processed yet"
    return S.RUNNING, Level.OK, f"running at {rate_hz:.1f} Hz"


def joint_stale(*, now: float, log: InputLog, setup_error: str = "", image_age: float | None = None,
                usable_image_age: float | None = None, image_timeout_s: float = 2.0, enc_age: float = math.inf,
                enc_stale: bool = False) -> str | None:
    """The message of a joint status that is STALE for the node's reasons (None: the monitor's report holds)."""
    if setup_error:
        return f"no estimate: the pipeline is not running ({setup_error})"
    if image_age is None or image_age > image_timeout_s:
        return "no image received yet" if image_age is None else f"no images for {image_age:.1f} s"
    if usable_image_age is None or usable_image_age > image_timeout_s:
        bad = _newest(log, now, "image")
        if bad is not None:
            since = "yet" if usable_image_age is None else f"for {usable_image_age:.1f} s"
            return f"no usable image {since}: {bad.message}"
    if enc_stale:
        never = not math.isfinite(enc_age)
        bad = _newest(log, now, "joint_states")
        if bad is not None:
            return f"no usable encoder data {'yet' if never else f'for {enc_age:.1f} s'}: {bad.message}"
        return ("no encoder data (joint_states) received yet" if never
                else f"no encoder data (joint_states) for {enc_age:.1f} s")
    return None
