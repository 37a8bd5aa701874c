"""When the estimator node runs one frame at a time and when it pipelines frames over two workers.

One frame at a time has the lower latency while a frame's work fits in the camera period: both cores serve
one frame, nothing waits for the other worker. Pipelined (the first network of frame k+1 beside the fovea and
fit of frame k) keeps up with a camera faster than that, at some latency. Measured on the 2-core AMD EPYC
(``benchmarks/node_latency.py``): at 30 Hz one frame at a time gave 29.5 / 35.7 ms p50 / p99 end to end,
pipelined 30.6 / 42.0; at 60 Hz one frame at a time processed 30 Hz, pipelined 35 Hz.

``auto`` runs one frame at a time and pipelines once images are being dropped: more than ``max_drops`` of
the last ``window`` images replaced before a worker took them. Frame times vary, so one late frame is not
enough. After ``retry_s`` pipelined it tries one frame at a time again. A try that drops again within
``settled_s`` doubles the wait before the next one, up to ``max_retry_s``; the node does not flap between
the two. No rclpy here: the node asks :meth:`Scheduler.choose` before taking each image.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass

MODES = ("auto", "sequential", "pipelined")


@dataclass(frozen=True)
class SchedulerConfig:
    window: int = 30  # the last input images over which drops are counted (1 s at 30 Hz)
    max_drops: int = 2  # one frame at a time -> pipelined when more of them than this were dropped
    retry_s: float = 5.0  # pipelined this long, then one frame at a time is tried again ...
    max_retry_s: float = 120.0  # ... waiting twice as long after each try that dropped again, up to this
    settled_s: float = 10.0  # a try that lasts this long resets the wait to retry_s

    def __post_init__(self):
        if self.window < 1 or self.max_drops < 0 or not (0 < self.retry_s <= self.max_retry_s) \
                or not self.settled_s >= 0:
            raise ValueError(f"invalid scheduler config {self}")


class Scheduler:
    """Chooses, image by image, whether the node pipelines (see the module docstring)."""

    def __init__(self, mode: str = "auto", config: SchedulerConfig = SchedulerConfig()):
        if mode not in MODES:
            raise ValueError(f"scheduling must be one of {', '.join(MODES)}, got {mode!r}")
        self.mode = mode
        self.config = config
        self.pipelined = mode == "pipelined"
        self.switches = 0
        self.retry_s = config.retry_s
        self._dropped: deque[bool] = deque(maxlen=config.window)
        self._since: float | None = None  # when the current state began
        self._retrying = False  # this run of one frame at a time is a try after a pipelined spell

    def on_image(self, dropped: bool) -> None:
        """An image arrived; ``dropped``: it replaced one that no worker had taken."""
        self._dropped.append(bool(dropped))

    def choose(self, now: float) -> bool:
        """Whether the next image is pipelined (its fovea and fit handed to the second worker)."""
        if self.mode != "auto":
            return self.pipelined
        if self._since is None:
            self._since = now
        if not self.pipelined:
            if sum(self._dropped) > self.config.max_drops:
                failed_try = self._retrying and now - self._since < self.config.settled_s
                self.retry_s = min(2.0 * self.retry_s, self.config.max_retry_s) if failed_try else self.config.retry_s
                self._switch(now, True)
        elif now - self._since >= self.retry_s:
            self._switch(now, False)
            self._retrying = True
        return self.pipelined

    def _switch(self, now: float, pipelined: bool) -> None:
        self.pipelined = pipelined
        self._since = now
        self._dropped.clear()
        self.switches += 1

    def describe(self) -> str:
        """For the pipeline status, e.g. 'auto: one frame at a time now, 3 switches'."""
        now = "pipelined" if self.pipelined else "one frame at a time"
        if self.mode != "auto":
            return f"{self.mode}: {now}"
        return f"auto: {now} now, {self.switches} switch{'es' if self.switches != 1 else ''}"
