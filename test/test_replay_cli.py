"""The replay tool's command line as a user types it: ``replay BAG --remap /camera/image_raw:=/image`` (a child
process, its own argv), on a tiny bag written here with rosbags (runtime requirements only)."""
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import rclpy
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image

from armpose_ros.ros.replay_node import split_ros_args

ROOT = Path(__file__).resolve().parent.parent


def tiny_bag(path: Path, n: int = 10, hz: float = 20.0) -> Path:
    """n 4x2 rgb8 images on /camera/image_raw (mcap)."""
    from rclpy.serialization import serialize_message

    from armpose_ros.replay import open_writer, typestore

    w = open_writer(path, "mcap")
    w.open()
    conn = w.add_connection("/camera/image_raw", "sensor_msgs/msg/Image", typestore=typestore())
    t0 = 1_767_225_600 * 10**9
    for k in range(n):
        m = Image(width=4, height=2, encoding="rgb8", step=12, data=bytes(24))
        t = t0 + int(k * 1e9 / hz)
        m.header.stamp.sec, m.header.stamp.nanosec = divmod(t, 10**9)
        w.write(conn, t, serialize_message(m))
    w.close()
    return path


def test_ros_args_are_split_off_and_a_bare_remap_stays_the_tools():
    own, ros = split_ros_args(["replay", "BAG", "--remap", "/a:=/b", "--ros-args", "-r", "x:=y", "--", "--loop"])
    assert own == ["BAG", "--remap", "/a:=/b", "--loop"] and ros == ["replay", "--ros-args", "-r", "x:=y"]


def replay_command(exe: list[str], bag: Path, env: dict, timeout: float = 60.0,
                   expected: int = 10) -> tuple[int, str, int]:
    """Run ``exe BAG --remap /camera/image_raw:=/image`` and count what arrives on /image: (rc, output, count)."""
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=int(env["ROS_DOMAIN_ID"]))
    node = rclpy.create_node("replay_cli_listener", context=ctx)
    got = []
    node.create_subscription(Image, "/image", got.append, QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE))
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(node)
    th = threading.Thread(target=ex.spin, daemon=True)
    th.start()
    try:
        args = [str(bag), "--remap", "/camera/image_raw:=/image", "--wait-for-subscribers", "20", "--delay", "0.5",
                "--quiet"]
        r = subprocess.run(exe + args, env=env, capture_output=True, text=True, timeout=timeout)
        deadline = time.monotonic() + 5.0  # the listener's executor may still be taking the last delivered frames
        while len(got) < expected and time.monotonic() < deadline:
            time.sleep(0.05)
    finally:
        ex.shutdown()
        th.join(timeout=5)
        node.destroy_node()
        rclpy.shutdown(context=ctx)
    return r.returncode, r.stdout + r.stderr, len(got)


def test_the_replay_command_line_remaps_a_topic(tmp_path, ros_env):
    bag = tiny_bag(tmp_path / "bag")
    env = dict(os.environ, **ros_env, PYTHONUNBUFFERED="1")
    rc, out, n = replay_command([sys.executable, "-m", "armpose_ros.ros.replay_node"], bag, env)
    assert rc == 0, out
    assert "expected at least one argument" not in out
    assert n == 10, out
