"""``ros2 run armpose_ros dashboard``: the operator's web page, its own node in its own process.

A thin rclpy layer over :mod:`armpose_ros.dashboard` (no ROS there): it subscribes ``/diagnostics`` and the
estimator's ``~/debug_image``, hands the statuses to :class:`~armpose_ros.dashboard.state.DashboardState` and the
live view (as JPEG, only while a page is open, at most ``max_fps``) to
:class:`~armpose_ros.dashboard.server.DashboardServer`, and watches the ROS graph for the estimator's
``/diagnostics`` publisher, so that the page's banner says at once when the estimator is gone.  Parameters:
``armpose_ros.params.DASHBOARD_PARAMETERS`` (docs/dashboard.md).

    ros2 run armpose_ros dashboard                                  # http://127.0.0.1:8080/
    python -m armpose_ros.ros.dashboard_node --ros-args -p port:=8081
"""
from __future__ import annotations

import os
import sys
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image

from ..dashboard.server import BindError, DashboardServer
from ..dashboard.state import DashboardState, Status
from ..dds import use_package_dds_profile
from ..image_decode import ImageDecodeError, decode_msg
from ..params import DASHBOARD_NODE_NAME, DASHBOARD_PARAMETERS

TOKEN_ENV = "ARMPOSE_DASHBOARD_TOKEN"


class DashboardNode(Node):
    """Starts the web server in its constructor (raising :class:`BindError` or ``OSError`` when it cannot serve)."""

    def __init__(self, **kwargs):
        super().__init__(DASHBOARD_NODE_NAME, **kwargs)
        p = {name: self.declare_parameter(name, d.default, ParameterDescriptor(description=d.description,
                                                                                read_only=True)).value
             for name, d in DASHBOARD_PARAMETERS.items()}
        self.params = p
        if int(p["nice"]) > 0:
            os.nice(int(p["nice"]))  # the estimator first: this process only serves a page
        token = str(p["token"]) or os.environ.get(TOKEN_ENV, "")
        self.state = DashboardState(str(p["estimator_name"]), history_s=float(p["history_s"]),
                                    alarm_log_size=int(p["alarm_log_size"]),
                                    estimator_timeout_s=float(p["estimator_timeout_s"]),
                                    image_timeout_s=float(p["image_timeout_s"]))
        self.server = DashboardServer(self.state, str(p["host"]), int(p["port"]), token, float(p["max_fps"]))
        self.url = self.server.start()
        self._jpeg_quality = int(min(100, max(1, int(p["jpeg_quality"]))))
        self._scale = float(p["live_view_scale"])
        if not 0.05 <= self._scale <= 1.0:
            raise ValueError(f"live_view_scale must be in [0.05, 1], not {self._scale}")
        self._frame_period = 1.0 / float(p["max_fps"]) if float(p["max_fps"]) > 0 else 0.1
        self._last_frame = -1e9
        self.frames_encoded = 0
        self.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, 50)
        self._image_sub = self.create_subscription(
            Image, str(p["debug_image_topic"]), self._on_image,
            QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.RELIABLE))
        self._timer = self.create_timer(0.5, self._on_timer)
        shown = self.url if not token else self.url.replace(token, "<token>")
        self.get_logger().info(f"dashboard on {shown} (estimator {p['estimator_name']}, live view from "
                               f"{self._image_sub.topic_name})")

    def _on_diagnostics(self, arr: DiagnosticArray) -> None:
        statuses = [Status.of(s.name, s.level, s.message, s.hardware_id, [(kv.key, kv.value) for kv in s.values])
                    for s in arr.status]
        if self.state.update(statuses, time.time()):
            self.server.notify()

    def _on_image(self, msg: Image) -> None:
        now = time.monotonic()
        self.state.image_arrived(time.time())
        if self.server.clients == 0 or now - self._last_frame < self._frame_period:
            return  # nobody looks, or the page had a frame recently: no work
        self._last_frame = now
        import cv2

        try:
            rgb = decode_msg(msg)
        except ImageDecodeError as e:
            self.get_logger().warning(f"live view: image not shown: {e}", throttle_duration_sec=5.0)
            return
        if self._scale < 1.0:
            rgb = cv2.resize(rgb, None, fx=self._scale, fy=self._scale, interpolation=cv2.INTER_AREA)
        ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                                [cv2.IMWRITE_JPEG_QUALITY, self._jpeg_quality])
        if ok:
            self.frames_encoded += 1
            self.server.push_frame(jpeg.tobytes())

    def _on_timer(self) -> None:
        """The estimator's presence from the graph (its /diagnostics publisher), and the ages on the page."""
        name = self.state.estimator_name
        try:
            pubs = self.get_publishers_info_by_topic("/diagnostics")
            self.state.set_estimator_present(any(i.node_name == name for i in pubs))
        except Exception:  # noqa: BLE001 -- the graph is a hint; the diagnostics' age decides without it
            self.state.set_estimator_present(None)
        self.server.notify()

    def destroy_node(self):
        self._timer.cancel()
        self.server.stop()
        return super().destroy_node()


def main(args=None) -> int:
    use_package_dds_profile()  # the live view's images through shared memory (config/fastdds.xml)
    rclpy.init(args=args)
    node = None
    executor = SingleThreadedExecutor()
    code = 0
    try:
        node = DashboardNode()
        print(f"armpose dashboard: {node.url if not node.server.token else node.url.split('?')[0] + '?token=...'}",
              flush=True)
        executor.add_node(node)
        executor.spin()
    except (BindError, OSError, ValueError) as e:
        print(f"armpose dashboard: cannot start: {e}", file=sys.stderr, flush=True)
        code = 2
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()
    return code


if __name__ == "__main__":
    sys.exit(main())
