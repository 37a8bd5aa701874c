"""The bag replay tool (armpose_ros.replay, armpose_ros.ros.replay_node): bag checks with clear errors,
timing, raw CDR pass-through, topic selection and remapping, start offset, /clock, loops, the CLI."""
import shutil
import threading
import time

import numpy as np
import pytest
import rclpy
from rclpy.executors import SingleThreadedExecutor

from armpose_ros.replay import (
    BagError,
    PlaybackClock,
    bag_info,
    copy_bag,
    header_stamp_ns,
    open_writer,
    parse_remaps,
    shift_header_stamp,
    typestore,
)
from armpose_ros.ros import replay_node
from armpose_ros.ros.replay_node import BagRecorder, Replayer
from offline.bags.scenario import build_bag, load_scenario

T0_NS = 1767225600 * 10**9


@pytest.fixture(scope="module")
def bag(tmp_path_factory):
    """1 s of blank images at 10 Hz, encoders and truth at 100 Hz."""
    out = tmp_path_factory.mktemp("replay") / "bag"
    build_bag(load_scenario({"name": "replay", "duration": 1.0, "images": "blank", "rates": {"image": 10.0},
                             "faults": [{"kind": "dropout", "start": 0.4, "end": 0.6}]}), out, progress=False)
    return out


# --- pure -------------------------------------------------------------------------------------

def test_remaps_clock_and_stamp_helpers():
    assert parse_remaps(["/a:=/b", "c:=d"]) == {"/a": "/b", "/c": "/d"}
    with pytest.raises(BagError, match="old:=new"):
        parse_remaps(["/a=/b"])
    now = [100.0]
    c = PlaybackClock(rate=2.0, monotonic=lambda: now[0])
    c.start(5_000_000_000)
    assert c.wall_for(6_000_000_000) == pytest.approx(100.5)
    now[0] = 101.0
    assert c.bag_now_ns() == 7_000_000_000
    with pytest.raises(BagError, match="rate must be > 0"):
        PlaybackClock(rate=0)
    ts = typestore()
    T = ts.types
    hdr = T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](sec=10, nanosec=900_000_000), frame_id="f")
    raw = bytes(ts.serialize_cdr(T["std_msgs/msg/String"](data="x"), "std_msgs/msg/String"))
    js = bytes(ts.serialize_cdr(T["sensor_msgs/msg/JointState"](header=hdr, name=["a"], position=np.array([1.0]),
                                                                  velocity=np.zeros(0), effort=np.zeros(0)),
                                "sensor_msgs/msg/JointState"))
    assert header_stamp_ns(js) == 10_900_000_000
    moved = shift_header_stamp(js, 2_200_000_000)
    m = ts.deserialize_cdr(moved, "sensor_msgs/msg/JointState")
    assert (m.header.stamp.sec, m.header.stamp.nanosec, m.header.frame_id, list(m.name)) == (13, 100_000_000, "f",
                                                                                             ["a"])
    assert len(moved) == len(js) and raw  # only the stamp bytes change


def test_bag_info(bag):
    info = bag_info(bag)
    assert info.storage == "mcap" and info.image_topics() == ["/camera/image_raw"]
    assert info.topics["/joint_states"].count == 81 and info.duration_s == pytest.approx(1.03, abs=0.01)
    assert "sensor_msgs/msg/Image" in info.summary()
    assert bag_info(bag / "bag.mcap").count == info.count  # a bare storage file works too


# --- clear errors -------------------------------------------------------------------------------

def _truncate(path, fraction=0.5):
    data = path.read_bytes()
    path.write_bytes(data[:int(len(data) * fraction)])


def test_truncated_mcap_bag_is_a_clear_error(bag, tmp_path):
    b = tmp_path / "cut"
    shutil.copytree(bag, b)
    _truncate(b / "bag.mcap")
    with pytest.raises(BagError, match=r"is truncated: the MCAP file ends after \d+ bytes without its footer"):
        bag_info(b)


def test_truncated_sqlite3_bag_is_a_clear_error(tmp_path):
    b = tmp_path / "db"
    build_bag(load_scenario({"name": "db", "duration": 0.5, "images": "blank", "rates": {"image": 5.0},
                             "storage": "sqlite3"}), b, progress=False)
    bag_info(b)  # intact: fine
    _truncate(b / "db.db3", 0.6)
    with pytest.raises(BagError, match="truncated"):
        bag_info(b)


def test_missing_metadata_or_bag_is_a_clear_error(bag, tmp_path):
    with pytest.raises(BagError, match="does not exist"):
        bag_info(tmp_path / "nope")
    b = tmp_path / "nometa"
    shutil.copytree(bag, b)
    (b / "metadata.yaml").unlink()
    with pytest.raises(BagError, match="has no metadata.yaml.*bag.mcap"):
        bag_info(b)


def _bag_with_unknown_type(tmp_path):
    out = tmp_path / "unknown"
    ts = typestore()
    T = ts.types
    w = open_writer(out)
    with w:
        ci = w.add_connection("/camera/image_raw", "sensor_msgs/msg/Image", typestore=ts)
        cw = w.add_connection("/widget", "acme_msgs/msg/Widget", msgdef="int32 x\n", rihs01="RIHS01_" + "0" * 64)
        img = T["sensor_msgs/msg/Image"](header=T["std_msgs/msg/Header"](stamp=T["builtin_interfaces/msg/Time"](
            sec=1, nanosec=0), frame_id="c"), height=1, width=1, encoding="rgb8", is_bigendian=0, step=3,
            data=np.zeros(3, np.uint8))
        w.write(ci, 1_000_000_000, ts.serialize_cdr(img, "sensor_msgs/msg/Image"))
        w.write(cw, 1_000_000_000, b"\x00\x01\x00\x00\x05\x00\x00\x00")
    return out


@pytest.fixture
def ros(ros_env):
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=int(ros_env["ROS_DOMAIN_ID"]))
    nodes = []

    def node(name):
        n = rclpy.create_node(name, context=ctx)
        nodes.append(n)
        return n
    ex = SingleThreadedExecutor(context=ctx)
    th = threading.Thread(target=ex.spin, daemon=True)
    th.start()
    yield ctx, ex, node
    ex.shutdown()
    th.join(timeout=5)
    for n in nodes:
        n.destroy_node()
    rclpy.shutdown(context=ctx)


def test_bag_without_image_topic_or_with_unknown_type_is_refused(bag, tmp_path, ros):
    _ctx, _ex, node = ros
    n = node("replay_errors")
    no_img = copy_bag(bag, tmp_path / "noimg")
    assert "/camera/image_raw" not in bag_info(no_img).topics and (no_img / "faults.json").is_file()
    with pytest.raises(BagError, match="contain no image topic.*--allow-no-image"):
        Replayer(n, no_img)
    Replayer(n, no_img, require_image=False).close()  # allowed on request
    with pytest.raises(BagError, match="the selected topics contain no image topic"):
        Replayer(n, bag, topics=["/joint_states"])
    with pytest.raises(BagError, match=r"topic\(s\) /nope not in bag"):
        Replayer(n, bag, topics=["/nope"])
    with pytest.raises(BagError, match="unknown message type acme_msgs/msg/Widget: its interface package 'acme_msgs' "
                                       "is not installed"):
        Replayer(n, _bag_with_unknown_type(tmp_path))
    with pytest.raises(BagError, match="beyond the end of the bag"):
        Replayer(n, bag, start_offset=5.0)


@pytest.mark.parametrize("case", ["truncated", "no_image", "unknown_type"])
def test_cli_reports_bag_errors_with_exit_status_2(bag, tmp_path, capsys, ros_env, case):
    if case == "truncated":
        b = tmp_path / "cut"
        shutil.copytree(bag, b)
        _truncate(b / "bag.mcap")
        text = "is truncated"
    elif case == "no_image":
        b, text = copy_bag(bag, tmp_path / "noimg"), "no image topic"
    else:
        b, text = _bag_with_unknown_type(tmp_path), "unknown message type acme_msgs/msg/Widget"
    assert replay_node.main(["replay", str(b), "-q"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("replay: error:") and text in err


# --- playback ------------------------------------------------------------------------------------

class Sink:
    def __init__(self, node, topics):
        self.got = {t: [] for t in topics}
        self.lock = threading.Lock()
        for t, cls in topics.items():
            node.create_subscription(cls, t, self._cb(t), 200, raw=True)

    def _cb(self, t):
        def cb(raw):
            with self.lock:
                self.got[t].append((time.monotonic(), raw))
        return cb


def test_replay_passes_raw_cdr_with_recorded_timing_remapping_and_clock(bag, ros):
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import Image, JointState

    from armpose_ros.replay import Bag

    _ctx, ex, node = ros
    sink_node = node("sink")
    sink = Sink(sink_node, {"/img": Image, "/joint_states": JointState, "/clock": Clock})
    ex.add_node(sink_node)
    rep = Replayer(node("replayer"), bag, rate=2.0, remap=["/camera/image_raw:=/img"], clock=True,
                   topics=["/camera/image_raw", "/joint_states"])
    assert rep.out_topic == {"/camera/image_raw": "/img", "/joint_states": "/joint_states"}
    assert rep.wait_for_subscribers(timeout=10) and rep.wait_for_subscribers(["/joint_states"], timeout=10)
    time.sleep(0.3)
    st = rep.play()
    time.sleep(0.3)
    assert st.published == {"/camera/image_raw": 11, "/joint_states": 81} and not st.stopped
    # rate 2: half the bag's 1.03 s (it must wait that long; a stalled machine may make it longer, but not
    # as long as rate 1)
    assert 1.03 / 2.0 - 0.05 <= st.wall_s < 0.95
    stored = {t: [m.data for m in Bag(bag).messages([t])] for t in ("/camera/image_raw", "/joint_states")}
    assert [r for _, r in sink.got["/img"]] == stored["/camera/image_raw"]  # byte for byte, in order
    assert [r for _, r in sink.got["/joint_states"]] == stored["/joint_states"]
    arrivals = np.array([t for t, _ in sink.got["/img"]])
    stamps = np.array([header_stamp_ns(r) for r in stored["/camera/image_raw"]])
    # recorded spacing / rate, within scheduling noise: each arrival's offset from its scheduled time agrees
    # with the others' (the median) to 60 ms, but for up to two late deliveries of the 11 (the executor's
    # callbacks lag when the machine stalls; without the recorded timing the offsets would spread over 0.5 s)
    offset = arrivals - (stamps - stamps[0]) * 1e-9 / 2.0
    late = np.abs(offset - np.median(offset)) > 0.06
    assert late.sum() <= 2, np.round(offset - np.median(offset), 3)
    assert np.ptp(arrivals) == pytest.approx((stamps[-1] - stamps[0]) * 1e-9 / 2.0, abs=0.2)
    ts = typestore()
    clk = [ts.deserialize_cdr(r, "rosgraph_msgs/msg/Clock").clock for _, r in sink.got["/clock"]]
    ns = [c.sec * 10**9 + c.nanosec for c in clk]
    assert len(ns) >= 20 and ns == sorted(ns)
    assert ns[0] >= T0_NS and ns[-1] == pytest.approx(T0_NS + 1.03e9, abs=0.15e9)
    rep.close()


def test_start_offset_topic_selection_and_loop_with_shifted_stamps(bag, ros):
    from sensor_msgs.msg import JointState

    _ctx, ex, node = ros
    sink_node = node("sink2")
    sink = Sink(sink_node, {"/js2": JointState})
    ex.add_node(sink_node)
    rep = Replayer(node("replayer2"), bag, rate=4.0, start_offset=0.5, topics=["/joint_states"], require_image=False,
                   remap=["joint_states:=js2"], loop=True, shift_stamps=True)
    assert rep.wait_for_subscribers(["/joint_states"], timeout=10)
    time.sleep(0.3)
    st = rep.play(duration_s=1.2)  # 0.63 s per loop (0.53 s of bag + one image period): two full passes
    time.sleep(0.3)
    assert st.loops == 2
    stamps = [header_stamp_ns(r) for _, r in sink.got["/js2"]]
    assert stamps[0] == T0_NS + 600_000_000  # 0.5 s offset; nothing between 0.4 and 0.6 (dropout)
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)  # still increasing over the loops
    assert stamps[-1] == T0_NS + 1_000_000_000 + rep.loop_period_ns  # the second pass, shifted by one loop
    assert 1.2 / 4.0 - 0.05 <= st.wall_s < 0.9  # rate 4 (a stalled machine may stretch it, rate 1 would be 1.2)
    rep.close()


def test_recorder_writes_what_it_receives_on_the_replay_time_axis(bag, ros, tmp_path):
    from sensor_msgs.msg import JointState

    _ctx, ex, node = ros
    rnode = node("recorder")
    rep = Replayer(node("replayer3"), bag, rate=4.0, topics=["/camera/image_raw", "/joint_states"])
    rec = BagRecorder(rnode, tmp_path / "rec", {"/joint_states": JointState}, clock_ns=rep.bag_now_ns)
    ex.add_node(rnode)
    assert rep.wait_for_subscribers(["/joint_states"], timeout=10)
    time.sleep(0.3)
    rep.play()
    time.sleep(0.3)
    rec.close()
    info = bag_info(tmp_path / "rec")
    assert info.topics["/joint_states"].count == 81
    assert T0_NS <= info.start_ns <= info.end_ns <= T0_NS + 1.5e9  # bag time, not wall time
    rep.close()


def test_cli_plays_a_bag(bag, ros_env, capsys):
    assert replay_node.main(["replay", str(bag), "--rate", "8", "--clock", "50", "--topics", "/camera/image_raw",
                             "/joint_states"]) == 0
    err = capsys.readouterr().err
    assert "replay: done, 92 messages" in err
    assert replay_node.main(["replay", str(bag), "--info"]) == 0
    assert "/ground_truth/faults" in capsys.readouterr().out
