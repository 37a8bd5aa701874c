"""The node's scheduling choice (armpose_ros.scheduling): pipelined only while one frame at a time drops images."""
import pytest

from armpose_ros.scheduling import Scheduler, SchedulerConfig


def images(s: Scheduler, pattern: str, t: float, period: float = 1 / 30) -> float:
    """Feed images ('x' dropped, '.' not), asking for a choice after each; returns the time after them."""
    for c in pattern:
        s.on_image(dropped=c == "x")
        s.choose(t)
        t += period
    return t


def test_fixed_modes_never_switch():
    for mode, piped in (("sequential", False), ("pipelined", True)):
        s = Scheduler(mode)
        images(s, "x" * 100, 0.0)
        assert s.pipelined is piped and s.switches == 0
        assert s.describe() == f"{mode}: {'pipelined' if piped else 'one frame at a time'}"


def test_auto_starts_one_frame_at_a_time_and_a_late_frame_is_not_enough():
    s = Scheduler("auto", SchedulerConfig(window=30, max_drops=2))
    images(s, ".........x.........x.........", 0.0)  # two drops within 30 images: still one frame at a time
    assert not s.pipelined and s.switches == 0
    assert s.describe() == "auto: one frame at a time now, 0 switches"


def test_auto_pipelines_on_drops_and_tries_again_with_a_growing_wait():
    cfg = SchedulerConfig(window=30, max_drops=2, retry_s=5.0, max_retry_s=20.0, settled_s=10.0)
    s = Scheduler("auto", cfg)
    dt = 0.1  # one image every 100 ms; times in the comments are the last image's
    t = images(s, "..x.x.x", 0.0, dt)  # 0.6 s: the third drop
    assert s.pipelined and s.switches == 1 and s.retry_s == 5.0
    t = images(s, "." * 40, t, dt)  # 4.6 s
    assert s.pipelined
    t = images(s, "." * 15, t, dt)  # 6.1 s: 5 s after the switch, one frame at a time is tried again
    assert not s.pipelined and s.switches == 2
    t = images(s, "x.x.x", t, dt)  # the try drops at once: pipelined, and the next try waits twice as long
    assert s.pipelined and s.switches == 3 and s.retry_s == 10.0
    t = images(s, "." * 90, t, dt)  # 9 s after
    assert s.pipelined
    t = images(s, "." * 20, t, dt)
    assert not s.pipelined
    t = images(s, "xxx", t, dt)
    assert s.pipelined and s.retry_s == 20.0
    t = images(s, "." * 190, t, dt)
    assert s.pipelined
    t = images(s, "." * 20, t, dt)  # 20 s after: tried again
    assert not s.pipelined
    t = images(s, "xxx", t, dt)  # failed again: the wait stays at its cap
    assert s.pipelined and s.retry_s == 20.0
    t = images(s, "." * 210, t, dt)  # tried again after 20 s ...
    assert not s.pipelined
    t = images(s, "." * 110, t, dt)  # ... and it holds for longer than settled_s
    images(s, "xxx", t, dt)  # a new load, not a failed try: the wait starts again at retry_s
    assert s.pipelined and s.retry_s == 5.0 and s.switches == 9


def test_bad_mode_and_config_are_refused():
    with pytest.raises(ValueError, match="scheduling must be one of auto, sequential, pipelined"):
        Scheduler("fast")
    with pytest.raises(ValueError, match="invalid scheduler config"):
        SchedulerConfig(retry_s=10.0, max_retry_s=5.0)
