"""``ros2 run armpose_ros replay <bag>``: play a rosbag2 bag as ``ros2 bag play`` does.

    ros2 run armpose_ros replay data/bags/demo --clock            # the node then runs with use_sim_time
    ros2 run armpose_ros replay BAG --rate 0.5 --start-offset 10 --topics /camera/image_raw /joint_states
    ros2 run armpose_ros replay BAG --remap /camera/image_raw:=/image --loop --shift-stamps

Messages keep their recorded timing (scaled by ``--rate``) and go out as the raw CDR bytes
stored in the bag (``Publisher.publish(bytes)``), with the QoS the recorder saw offered
(reliable, depth 10 when the bag does not say).  ``--clock [HZ]`` publishes ``/clock`` from the
bag time (default 100 Hz) so that nodes can run with ``use_sim_time``.  ``--loop`` starts over at
the end; with ``--shift-stamps`` every loop moves the ``header.stamp`` of messages that have a
header (and ``/clock``) forward by the bag length, so time keeps increasing.

A bag that cannot be played (missing, truncated or damaged, without an image topic, with a
message type that is not installed) stops the tool before anything is published, with exit
status 2 and a message saying why.

:class:`Replayer` is the same player for use inside a process (tests, demo, benchmarks);
:class:`BagRecorder` records topics to a bag with rosbags (raw, as received).
"""
from __future__ import annotations

import argparse
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import rclpy
from rclpy.duration import Duration
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from ..dds import use_package_dds_profile
from ..replay import (
    Bag,
    BagError,
    PlaybackClock,
    image_period_ns,
    message_class,
    parse_remaps,
    select_topics,
    shift_header_stamp,
    sleep_until,
)

NODE_NAME = "armpose_replay"


def qos_from_bag(profiles) -> QoSProfile:
    """The rclpy QoS of a recorded topic: reliable / transient_local only if every recorded publisher
    offered it (like ros2 bag play); depth 10 unless the recording says more."""
    from rosbags.interfaces import QosDurability, QosReliability

    depth, reliable, transient = 10, True, False
    if profiles:
        reliable = all(p.reliability != QosReliability.BEST_EFFORT for p in profiles)
        transient = all(p.durability == QosDurability.TRANSIENT_LOCAL for p in profiles)
        depth = max([10] + [int(p.depth) for p in profiles if int(p.depth) > 0])
    return QoSProfile(depth=depth, history=HistoryPolicy.KEEP_LAST,
                      reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if transient else DurabilityPolicy.VOLATILE)


@dataclass
class PlayStats:
    published: dict[str, int] = field(default_factory=dict)
    loops: int = 0
    wall_s: float = 0.0
    bag_s: float = 0.0
    max_lateness_s: float = 0.0  # worst delay of a message behind its due time
    stopped: bool = False

    @property
    def total(self) -> int:
        return sum(self.published.values())


class Replayer:
    """Plays a bag through publishers of ``node`` (any rclpy node; it need not be spinning)."""

    def __init__(self, node, bag, *, rate: float = 1.0, start_offset: float = 0.0, topics=None, remap=None,
                 clock: bool = False, clock_rate: float = 100.0, loop: bool = False, shift_stamps: bool = False,
                 require_image: bool = True, progress=None):
        self.node = node
        self.bag = bag if isinstance(bag, Bag) else Bag(bag)
        info = self.bag.info
        if start_offset < 0:
            raise BagError(f"--start-offset must be >= 0, got {start_offset}")
        if start_offset > info.duration_s:
            raise BagError(f"--start-offset {start_offset} s is beyond the end of the bag ({info.duration_s:.2f} s)")
        if clock and not clock_rate > 0:
            raise BagError(f"--clock rate must be > 0 Hz, got {clock_rate}")
        self.topics = select_topics(info, topics, require_image=require_image)
        self.remap = parse_remaps(remap)
        self.clock = PlaybackClock(rate)
        self.rate = float(rate)
        self.start_ns = info.start_ns + int(round(start_offset * 1e9))
        self.loop, self.shift_stamps = bool(loop), bool(shift_stamps)
        self.loop_period_ns = (info.end_ns - self.start_ns) + image_period_ns(info)
        self.progress = progress
        classes = {t.name: message_class(t.msgtype) for t in self.topics}  # BagError before any publisher
        self.publishers = {}
        self.out_topic = {}
        for t in self.topics:
            out = self.remap.get(t.name, t.name)
            self.out_topic[t.name] = out
            self.publishers[t.name] = node.create_publisher(classes[t.name], out, qos_from_bag(t.qos))
        self.header_first = {t.name: t.header_first for t in self.topics}
        self._clock_pub = None
        self._clock_period = 1.0 / clock_rate if clock else None
        if clock:
            from rosgraph_msgs.msg import Clock
            self._clock_pub = node.create_publisher(Clock, "/clock", QoSProfile(depth=1))
        self._stop = threading.Event()
        self._loop_offset_ns = 0
        self._preroll: tuple[float, int] | None = None
        self._clock_thread: threading.Thread | None = None
        self.stats = PlayStats()

    # --- helpers for the caller ------------------------------------------------------------
    def publisher(self, bag_topic: str):
        return self.publishers[bag_topic]

    def wait_for_subscribers(self, topics=None, timeout: float = 10.0, count: int = 1) -> bool:
        """Wait until each of ``topics`` (bag names; default: the image topics) has ``count`` subscribers."""
        names = topics or [t.name for t in self.topics if t.msgtype.startswith("sensor_msgs/msg/") and
                           t.msgtype.endswith("Image")]
        end = time.monotonic() + timeout
        while True:
            if all(self.publishers[n].get_subscription_count() >= count for n in names):
                return True
            if time.monotonic() >= end:
                return False
            time.sleep(0.01)

    def bag_now_ns(self) -> int:
        """The bag time now (what /clock says), including the loop shift.  Before playing: the bag start,
        or with :meth:`start_clock` a clock running up to just before it."""
        if not self.clock.started:
            if self._preroll is not None:
                m0, b0 = self._preroll
                return min(self.start_ns - 1_000_000, b0 + int((time.monotonic() - m0) * 1e9))
            return self.start_ns
        return self.clock.bag_now_ns()

    def start_clock(self, preroll_s: float = 60.0) -> None:
        """Publish /clock already before playing, running from ``preroll_s`` before the bag start (and
        stopping just before it), so that nodes on sim time run their timers while they start up."""
        if self._clock_pub is None or self._clock_thread is not None:
            return
        self._preroll = (time.monotonic(), self.start_ns - int(preroll_s * 1e9))
        self._clock_thread = threading.Thread(target=self._clock_loop, name="replay_clock", daemon=True)
        self._clock_thread.start()

    def stop(self) -> None:
        self._stop.set()

    # --- playback -------------------------------------------------------------------------------
    def _publish_clock(self) -> bool:
        """/clock = the bag time now; False once the context went down."""
        from builtin_interfaces.msg import Time
        from rosgraph_msgs.msg import Clock

        ns = self.bag_now_ns()
        msg = Clock()
        msg.clock = Time(sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)
        try:
            self._clock_pub.publish(msg)
        except Exception:  # the context went down
            return False
        return True

    def _clock_loop(self):
        nxt = time.monotonic()
        while not self._stop.is_set():
            if not self._publish_clock():
                return
            nxt += self._clock_period
            if not sleep_until(nxt, self._stop):
                return

    def play(self, duration_s: float | None = None) -> PlayStats:
        """Play (blocking) to the end of the bag, or for ``duration_s`` of bag time with ``loop``."""
        st = self.stats
        names = [t.name for t in self.topics]
        self.clock.start(self.start_ns)
        wall0 = time.monotonic()
        if self._clock_pub is not None and self._clock_thread is None:
            self._clock_thread = threading.Thread(target=self._clock_loop, name="replay_clock", daemon=True)
            self._clock_thread.start()
        end_ns = None if duration_s is None else self.start_ns + int(duration_s * 1e9)
        last_progress = 0.0
        try:
            while True:
                offset = self._loop_offset_ns if self.shift_stamps else 0
                for m in self.bag.messages(names, start_ns=self.start_ns):
                    t_play = m.t_ns + self._loop_offset_ns  # where it sits on the continuous playback axis
                    if end_ns is not None and t_play > end_ns:
                        return st
                    if not sleep_until(self.clock.wall_for(t_play), self._stop):
                        st.stopped = True
                        return st
                    st.max_lateness_s = max(st.max_lateness_s, time.monotonic() - self.clock.wall_for(t_play))
                    data = shift_header_stamp(m.data, offset) if (offset and self.header_first[m.topic]) else m.data
                    self.publishers[m.topic].publish(data)
                    st.published[m.topic] = st.published.get(m.topic, 0) + 1
                    st.bag_s = (t_play - self.start_ns) * 1e-9
                    if self.progress is not None and time.monotonic() - last_progress > 1.0:
                        last_progress = time.monotonic()
                        self.progress(st)
                if not self.loop or self._stop.is_set():
                    return st
                st.loops += 1
                self._loop_offset_ns += self.loop_period_ns
        finally:
            st.wall_s = time.monotonic() - wall0
            self._stop.set()
            if self._clock_thread is not None:
                self._clock_thread.join(timeout=1.0)
                # a last /clock where playback ended: a clock thread held up by the machine near the end
                # would otherwise leave sim time short of the last messages
                self._publish_clock()

    def close(self, ack_timeout_s: float = 2.0) -> None:
        """Stop, and give reliable subscribers up to ``ack_timeout_s`` to acknowledge the last messages before the
        publishers go: a replay that exits at once can lose its final frames in flight."""
        self.stop()
        for p in self.publishers.values():
            p.wait_for_all_acked(Duration(nanoseconds=int(ack_timeout_s * 1e9)))
            self.node.destroy_publisher(p)
        if self._clock_pub is not None:
            self.node.destroy_publisher(self._clock_pub)
        self.publishers = {}


class BagRecorder:
    """Records topics of ``node`` to a rosbag2 bag with rosbags, raw.  ``topics``: {name: message class}.
    Message times are ``clock_ns()`` at arrival (default: the node's clock), e.g. a
    :meth:`Replayer.bag_now_ns` so that the recording shares the replayed bag's time axis."""

    def __init__(self, node, path, topics: dict, storage: str = "mcap", clock_ns=None, qos=None):
        from ..replay import open_writer, typestore

        self.node = node
        self.path = Path(path)
        self._lock = threading.Lock()
        self._clock_ns = clock_ns or (lambda: node.get_clock().now().nanoseconds)
        self.writer = open_writer(self.path, storage)
        self.writer.open()
        ts = typestore()
        self.counts: dict[str, int] = {}
        self._subs = []
        self._conns = {}
        self._closed = False
        for name, cls in topics.items():
            msgtype = msgtype_of(cls)
            self._conns[name] = self.writer.add_connection(name, msgtype, typestore=ts)
            self.counts[name] = 0
            q = qos or QoSProfile(depth=200, reliability=ReliabilityPolicy.RELIABLE)
            self._subs.append(node.create_subscription(cls, name, self._cb(name), q, raw=True))

    def _cb(self, name):
        conn = self._conns[name]

        def cb(raw: bytes):
            with self._lock:
                if self._closed:
                    return
                self.writer.write(conn, int(self._clock_ns()), raw)
                self.counts[name] += 1
        return cb

    def publisher_count(self) -> int:
        return min(s.get_publisher_count() for s in self._subs) if self._subs else 0

    def close(self) -> Path:
        with self._lock:
            if self._closed:
                return self.path
            self._closed = True
        for s in self._subs:
            self.node.destroy_subscription(s)
        with self._lock:
            self.writer.close()
        return self.path


def msgtype_of(cls) -> str:
    """'sensor_msgs/msg/Image' for the rclpy class sensor_msgs.msg.Image."""
    pkg, kind = cls.__module__.split(".")[:2]
    return f"{pkg}/{kind}/{cls.__name__}"


# --- the command line -------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(prog="ros2 run armpose_ros replay",
                                 description="Play a rosbag2 bag (mcap or sqlite3) with its recorded timing, as raw "
                                             "CDR, like 'ros2 bag play'.")
    ap.add_argument("bag", help="rosbag2 folder (with metadata.yaml) or an .mcap / .db3 file")
    ap.add_argument("-r", "--rate", type=float, default=1.0, help="playback speed factor (default 1.0)")
    ap.add_argument("--start-offset", type=float, default=0.0, metavar="S", help="skip the first S seconds")
    ap.add_argument("--topics", nargs="+", default=None, metavar="TOPIC", help="play only these topics")
    ap.add_argument("--remap", "-m", nargs="+", default=[], metavar="OLD:=NEW", help="publish topic OLD as NEW")
    ap.add_argument("--clock", nargs="?", type=float, const=100.0, default=None, metavar="HZ",
                    help="publish /clock from the bag time at HZ (default 100) for nodes with use_sim_time")
    ap.add_argument("-l", "--loop", action="store_true", help="start over at the end, until interrupted")
    ap.add_argument("--shift-stamps", action="store_true",
                    help="with --loop: move header stamps (and /clock) forward by the bag length on every loop")
    ap.add_argument("--duration", type=float, default=None, metavar="S",
                    help="stop after S seconds of bag time (with --loop: total over the loops)")
    ap.add_argument("--delay", type=float, default=0.0, metavar="S", help="wait S seconds before playing")
    ap.add_argument("--wait-for-subscribers", type=float, default=0.0, metavar="S",
                    help="wait up to S seconds for a subscriber on the image topic(s) before playing")
    ap.add_argument("--allow-no-image", action="store_true", help="play a bag without an image topic")
    ap.add_argument("--info", action="store_true", help="print the bag's topics and exit")
    ap.add_argument("-q", "--quiet", action="store_true", help="no progress output")
    return ap


def split_ros_args(argv: list[str]) -> tuple[list[str], list[str]]:
    """(the tool's own arguments, the program name + the ``--ros-args ... [--]`` parts for rclpy).  Not rclpy's
    ``remove_ros_args``: it takes a bare ``OLD:=NEW`` for a (deprecated) ROS remap rule and strips it, which left
    ``--remap /camera/image_raw:=/image`` without its argument."""
    own, ros, in_ros = [], argv[:1], False
    for a in argv[1:]:
        if a == "--ros-args":
            in_ros = True
            ros.append(a)
        elif in_ros and a == "--":
            in_ros = False
        else:
            (ros if in_ros else own).append(a)
    return own, ros


def main(args=None) -> int:
    argv = sys.argv if args is None else list(args)
    own, ros_argv = split_ros_args(argv)
    a = build_parser().parse_args(own)
    try:
        bag = Bag(a.bag)
    except BagError as e:
        print(f"replay: error: {e}", file=sys.stderr)
        return 2
    if a.info:
        print(bag.info.summary())
        return 0
    use_package_dds_profile()  # images through shared memory, not fragmented UDP (config/fastdds.xml)
    rclpy.init(args=ros_argv)
    node = None
    rep = None
    try:
        node = rclpy.create_node(NODE_NAME)
        try:
            rep = Replayer(node, bag, rate=a.rate, start_offset=a.start_offset, topics=a.topics, remap=a.remap,
                           clock=a.clock is not None, clock_rate=a.clock or 100.0, loop=a.loop,
                           shift_stamps=a.shift_stamps, require_image=not a.allow_no_image,
                           progress=None if a.quiet else _progress(bag))
        except BagError as e:
            print(f"replay: error: {e}", file=sys.stderr)
            return 2
        if not a.quiet:
            print(bag.info.summary(), file=sys.stderr)
            for src, dst in rep.out_topic.items():
                if src != dst:
                    print(f"  remapped {src} -> {dst}", file=sys.stderr)
        if a.wait_for_subscribers > 0 and not rep.wait_for_subscribers(timeout=a.wait_for_subscribers):
            print(f"replay: no subscriber on the image topic after {a.wait_for_subscribers} s; playing anyway",
                  file=sys.stderr)
        if a.delay > 0:
            time.sleep(a.delay)
        try:
            st = rep.play(a.duration)
        except BagError as e:
            print(f"\nreplay: error: {e}", file=sys.stderr)
            return 2
        if not a.quiet:
            print(f"\nreplay: done, {st.total} messages in {st.wall_s:.1f} s ({st.loops} loops, worst lateness "
                  f"{st.max_lateness_s * 1e3:.1f} ms)", file=sys.stderr)
        return 0
    except KeyboardInterrupt:
        return 130
    finally:
        if rep is not None:
            rep.close()
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


def _progress(bag):
    dur = bag.info.duration_s

    def show(st: PlayStats):
        loop = f" loop {st.loops + 1}" if st.loops else ""
        print(f"\rreplay: {st.bag_s % max(dur, 1e-9) if st.loops else st.bag_s:7.2f} / {dur:.2f} s{loop}, "
              f"{st.total} messages", end="", file=sys.stderr, flush=True)
    return show


if __name__ == "__main__":
    sys.exit(main())
