"""``ros2 run armpose_ros dashboard``: the operator's web page, its own node in its own process.

A thin rclpy layer over :mod:`armpose_ros.dashboard` (no ROS there): it subscribes ``/diagnostics``, hands the
statuses to :class:`~armpose_ros.dashboard.state.DashboardState`, and makes the live view itself, so that the
estimator spends nothing on it: the camera's images (``image_topic``, the estimator's input), each sent (as JPEG,
only while a page is open, at most ``max_fps``) once the estimate of the same stamp arrives, with the estimated
and encoder skeletons projected here and drawn by the page.  It watches the ROS graph for the estimator's
``/diagnostics`` publisher, so that the page's banner says at once when the estimator is gone.  Parameters:
``armpose_ros.params.DASHBOARD_PARAMETERS`` (docs/dashboard.md).

    ros2 run armpose_ros dashboard                                  # http://127.0.0.1:8080/
    python -m armpose_ros.ros.dashboard_node --ros-args -p port:=8081 -p image_topic:=/camera/image_raw
"""
from __future__ import annotations

import os
import struct
import sys
import time

import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import Image, JointState

from ..camera import CameraModel
from ..dashboard.server import BindError, DashboardServer
from ..dashboard.state import DashboardState, Status
from ..dds import use_package_dds_profile
from ..image_decode import ImageDecodeError, decode_msg
from ..inference import ModelFiles
from ..metadata import ModelMetadata
from ..overlay import skeleton_pixels
from ..params import DASHBOARD_NODE_NAME, DASHBOARD_PARAMETERS
from .estimator_node import DEFAULT_CAMERA, DEFAULT_MODEL, default_file, stamp_to_sec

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
        cam = str(p["camera_config"]) or default_file(*DEFAULT_CAMERA)[0]
        model = str(p["model_path"]) or default_file(*DEFAULT_MODEL)[0]
        try:  # what the skeletons are projected with: the estimator's defaults
            self.camera = CameraModel.from_yaml(cam)
            self.robot = ModelMetadata.load(ModelFiles.beside(model).metadata).robot
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise ValueError(f"cannot draw the skeletons: camera {cam} or model {model}: {e}") from e
        self._frame_period = 1.0 / float(p["max_fps"]) if float(p["max_fps"]) > 0 else 0.1
        self._last_frame = -1e9
        self._images: dict[float, bytes] = {}  # the latest images (serialized) by stamp, waiting for their estimate
        self._encoder: bytes | None = None  # the latest encoder message, serialized
        self.frames_encoded = 0
        self.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, 50)
        viewer = QoSProfile(depth=2, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.BEST_EFFORT)
        # raw: an image is deserialized only when it is shown (a third of them at most), not on arrival
        self._image_sub = self.create_subscription(Image, str(p["image_topic"]), self._on_image, viewer, raw=True)
        self.create_subscription(JointState, str(p["estimate_topic"]), self._on_estimate, 10)
        # raw as well: the encoders come at 100 Hz or more, their skeleton is drawn at most max_fps
        self.create_subscription(JointState, str(p["encoder_topic"]), self._on_encoder, 10, raw=True)
        self._timer = self.create_timer(0.5, self._on_timer)
        shown = self.url if not token else self.url.replace(token, "<token>")
        self.get_logger().info(f"dashboard on {shown} (estimator {p['estimator_name']}, live view from "
                               f"{self._image_sub.topic_name})")

    def _on_diagnostics(self, arr: DiagnosticArray) -> None:
        statuses = [Status.of(s.name, s.level, s.message, s.hardware_id, [(kv.key, kv.value) for kv in s.values])
                    for s in arr.status]
        if self.state.update(statuses, time.time()):
            self.server.notify()

    def _on_image(self, data: bytes) -> None:
        """A camera image, still serialized (CDR): kept by its stamp until its estimate comes."""
        self.state.image_arrived(time.time())
        if self.server.clients == 0 or len(data) < 12:
            return  # nobody looks: no work
        sec, nsec = struct.unpack_from("<iI" if data[1] == 1 else ">iI", data, 4)  # after the encapsulation header
        self._images[sec + nsec * 1e-9] = data
        while len(self._images) > 4:
            self._images.pop(next(iter(self._images)))

    def _on_encoder(self, data: bytes) -> None:
        self._encoder = data  # deserialized when a frame is drawn

    def _on_estimate(self, msg: JointState) -> None:
        """The estimate of an image: that image, at most ``max_fps``, with both skeletons."""
        now = time.monotonic()
        if self.server.clients == 0 or now - self._last_frame < self._frame_period:
            return
        data = self._images.pop(stamp_to_sec(msg.header.stamp), None)
        if data is None:
            return
        self._last_frame = now
        import cv2

        try:
            rgb = decode_msg(deserialize_message(data, Image))
        except (ImageDecodeError, RuntimeError, ValueError, TypeError) as e:  # a malformed message: not shown
            self.get_logger().warning(f"live view: image not shown: {e}", throttle_duration_sec=5.0)
            return
        if self._scale < 1.0:
            rgb = cv2.resize(rgb, None, fx=self._scale, fy=self._scale, interpolation=cv2.INTER_AREA)
        ok, jpeg = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR),
                                [cv2.IMWRITE_JPEG_QUALITY, self._jpeg_quality])
        if ok:
            self.frames_encoded += 1
            self.server.push_frame(jpeg.tobytes(), self._skeletons(msg, rgb.shape[1], rgb.shape[0]))

    def _skeletons(self, est: JointState, width: int, height: int) -> dict:
        """The overlay the page draws on the frame: both skeletons' pixels (in the sent image's), the edges."""
        names = self.robot.joint_names

        def pose(m: JointState | None):
            if m is None:
                return None
            by = dict(zip(m.name, m.position, strict=False))
            q = [by.get(n, float("nan")) for n in names]
            if not any(n in by for n in names) and len(m.position) == len(names):
                q = list(m.position)  # other names (the estimator's joint_names): in the chain's order
            return q if all(v == v for v in q) else None  # NaN: no skeleton

        out = {"type": "overlay", "stamp": stamp_to_sec(est.header.stamp), "width": width, "height": height}
        enc = None
        if self._encoder is not None:
            try:
                enc = deserialize_message(self._encoder, JointState)
            except (RuntimeError, ValueError, TypeError):
                enc = None  # a malformed message: no encoder skeleton on this frame
        for key, m in (("estimate", est), ("encoder", enc)):
            q = pose(m)
            if q is None:
                out[key] = None
                continue
            uv, edges = skeleton_pixels(self.robot, self.camera, q)
            uv = uv * (width / self.camera.width)  # the camera's pixels -> the sent image's
            out[key] = [[round(float(u), 1), round(float(v), 1)] if u == u and v == v else None for u, v in uv]
            out["edges"] = [list(e) for e in edges]
        return out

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
