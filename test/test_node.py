"""The estimator node in-process (rclpy, isolated domain, ROS_PYTHON_CHECK_FIELDS=1).

Images and encoder states go in through DDS; estimated JointStates and diagnostics come out.
Most tests inject a deterministic estimator core (a test double that returns the true angles
of each image stamp from a table) so that the node's wiring, pairing and fault logic can be
checked exactly; one test runs the real ONNX + fitting path with the tiny exported model.
"""
import array
import itertools
import json
import shutil
import threading
import time

import numpy as np
import pytest
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.qos import QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import Image, JointState, PointCloud2

from armpose_ros.camera import CameraModel
from armpose_ros.estimator import Estimate
from armpose_ros.image_decode import encode_rgb
from armpose_ros.paths import data_file
from armpose_ros.ros.estimator_node import EstimatorNode

J = [f"joint_a{i}" for i in range(1, 7)]
STATUS_NAMES = [f"armpose_estimator: {j}" for j in J] + ["armpose_estimator: pipeline"]
OK, WARN, ERROR, STALE = DiagnosticStatus.OK, DiagnosticStatus.WARN, DiagnosticStatus.ERROR, DiagnosticStatus.STALE
_ns = itertools.count()


def to_time(t: float):
    from builtin_interfaces.msg import Time
    sec, nsec = divmod(int(round(t * 1e9)), 10**9)
    return Time(sec=sec, nanosec=nsec)


def motion(t):
    return np.radians([20 * np.sin(t), -40 + 10 * np.sin(0.7 * t), 30 + 10 * np.cos(0.5 * t),
                       30 * np.sin(0.4 * t), 20 * np.sin(0.6 * t), 60 * np.sin(0.3 * t)])


def values(status) -> dict:
    return {kv.key: kv.value for kv in status.values}


def status(arr, name):
    return next(s for s in arr.status if s.name == f"armpose_estimator: {name}")


class LookupEstimator:
    """Test double of the estimator core: the true angles of each stamp, with high confidence."""

    model_name = "lookup"

    def __init__(self, robot, camera, delay: float = 0.0):
        self.robot, self.camera, self.delay = robot, camera, delay
        self.joint_names = list(robot.joint_names)
        self.table: dict[float, np.ndarray] = {}
        self.confidence = np.ones(6)
        self.last_image = None

    def estimate(self, image_rgb, stamp=None):
        self.last_image = np.array(image_rgb)
        if self.delay:
            time.sleep(self.delay)
        q = self.table.get(round(stamp, 6), motion(stamp))
        return Estimate(q=np.asarray(q, float), confidence=self.confidence.copy(), kept=np.ones(4, bool),
                        points=np.zeros((4, 3)), stamp=stamp, timings={"preprocess": 0.0, "onnx": 0.0, "fit": 0.0})


class StagedLookupEstimator(LookupEstimator):
    """The lookup double split into the estimator's two stages (each taking ``stage_s``), recording which thread ran
    each stage of which frame and when."""

    def __init__(self, robot, camera, stage_s: float = 0.05, fail_first_on=()):
        super().__init__(robot, camera)
        self.stage_s, self.fail_first_on = stage_s, set(fail_first_on)
        self.log: list[tuple[str, float, float, float, str]] = []  # (stage, image tag, start, end, thread)
        self._log_lock = threading.Lock()

    def _record(self, stage, tag, t0):
        with self._log_lock:
            self.log.append((stage, tag, t0, time.monotonic(), threading.current_thread().name))

    def first_stage(self, image_rgb):
        t0, tag = time.monotonic(), float(image_rgb[0, 0, 0])
        if tag in self.fail_first_on:
            raise ValueError(f"first stage refuses image {tag:g}")
        time.sleep(self.stage_s)
        self._record("first", tag, t0)
        return np.array(image_rgb)

    def second_stage(self, first, stamp=None):
        t0 = time.monotonic()
        time.sleep(self.stage_s)
        est = self.estimate(first, stamp)
        self._record("second", float(first[0, 0, 0]), t0)
        return est


class Driver:
    """The other side of the node: publishes image and joint_states, records what comes out."""

    def __init__(self, ctx, ns: str, hwid: str, extra: bool = False):
        self.node = rclpy.create_node("driver", namespace=ns, context=ctx)
        self.hwid = hwid
        self.img_pub = self.node.create_publisher(Image, "image", QoSProfile(depth=10,
                                                  reliability=ReliabilityPolicy.RELIABLE))
        self.js_pub = self.node.create_publisher(JointState, "joint_states", 100)
        self.cond = threading.Condition()
        self.estimates: list[JointState] = []
        self.diags: list[DiagnosticArray] = []
        self.debug: list[Image] = []
        self.points: list[PointCloud2] = []
        self.node.create_subscription(JointState, f"{ns}/armpose_estimator/joint_states",
                                      lambda m: self._add(self.estimates, m), 100)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 100)
        if extra:
            self.node.create_subscription(Image, f"{ns}/armpose_estimator/debug_image",
                                          lambda m: self._add(self.debug, m), 5)
            self.node.create_subscription(PointCloud2, f"{ns}/armpose_estimator/points",
                                          lambda m: self._add(self.points, m), 5)
        self.image = np.random.default_rng(1).integers(0, 256, size=(480, 640, 3), dtype=np.uint8)
        self.rgb8, _ = encode_rgb(self.image)

    def _add(self, lst, m):
        with self.cond:
            lst.append(m)
            self.cond.notify_all()

    def _on_diag(self, arr):
        if arr.status and arr.status[0].hardware_id == self.hwid:
            self._add(self.diags, arr)

    def wait_until(self, pred, timeout=5.0):
        end = time.monotonic() + timeout
        with self.cond:
            while not pred():
                left = end - time.monotonic()
                if left <= 0:
                    return False
                self.cond.wait(left)
        return True

    def send_joints(self, t, q, names=J):
        m = JointState()
        m.header.stamp = to_time(t)
        m.name = list(names)
        m.position = [float(v) for v in q]
        self.js_pub.publish(m)

    def send_image(self, t, *, encoding="rgb8", width=640, height=480, step=None, data=None, is_bigendian=0,
                   wait=True, timeout=5.0):
        m = Image()
        m.header.stamp = to_time(t)
        m.header.frame_id = "camera_optical_frame"
        m.width, m.height, m.encoding, m.is_bigendian = width, height, encoding, is_bigendian
        m.step = width * 3 if step is None else step
        m.data = self.rgb8 if data is None else data
        n = len(self.estimates)
        self.img_pub.publish(m)
        if not wait:
            return None
        ok = self.wait_until(lambda: any(e.header.stamp == m.header.stamp for e in self.estimates[n:]), timeout)
        return next(e for e in self.estimates[n:] if e.header.stamp == m.header.stamp) if ok else None

    def frame(self, t, q_enc, **kw):
        """Encoder samples around t (so the node interpolates), then the image; returns the estimate."""
        self.send_joints(t - 0.01, q_enc)
        self.send_joints(t + 0.01, q_enc)
        return self.send_image(t, **kw)

    def wait_diag(self, pred, timeout=5.0, since=0):
        found = []

        def check():
            for arr in self.diags[since:]:
                if pred(arr):
                    found.append(arr)
                    return True
            return False

        return found[0] if self.wait_until(check, timeout) else None


def pipeline_has(text, level=None):
    def pred(arr):
        s = status(arr, "pipeline")
        hit = text in s.message or any(text in v for v in values(s).values())
        return hit and (level is None or s.level == level)
    return pred


@pytest.fixture(scope="module")
def ros(ros_env):
    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=int(ros_env["ROS_DOMAIN_ID"]))
    ex = SingleThreadedExecutor(context=ctx)
    th = threading.Thread(target=ex.spin, daemon=True)
    th.start()
    yield ctx, ex
    ex.shutdown()
    th.join(timeout=5)
    rclpy.shutdown(context=ctx)


@pytest.fixture(scope="module")
def robot_and_camera():
    from armpose_ros.metadata import ModelMetadata
    return (ModelMetadata.load(data_file("models", "kr6r900sixx.json")).robot,
            CameraModel.from_yaml(data_file("config", "camera.yaml")))


@pytest.fixture
def make_node(ros, robot_and_camera):
    ctx, ex = ros
    made = []

    def make(params=None, estimator="lookup", extra=False, wait_match=True, delay=0.0):
        k = next(_ns)
        ns, hwid = f"/t{k}", f"test_arm_{k}"
        p = {"hardware_id": hwid, "diagnostics_period_s": 0.2}
        p.update(params or {})
        if estimator == "lookup":
            estimator = LookupEstimator(*robot_and_camera, delay=delay)
        node = EstimatorNode(estimator, context=ctx, namespace=ns,
                             parameter_overrides=[Parameter(n, value=v) for n, v in p.items()])
        drv = Driver(ctx, ns, hwid, extra)
        ex.add_node(node)
        ex.add_node(drv.node)
        made.append((node, drv))
        if wait_match:
            end = time.monotonic() + 10
            while not _matched(node, drv):
                assert time.monotonic() < end, "the driver and the node did not match"
                time.sleep(0.01)
        return node, drv

    yield make
    for node, drv in made:
        ex.remove_node(node)
        ex.remove_node(drv.node)
        node.destroy_node()
        drv.node.destroy_node()


def _matched(node, drv):
    return (drv.img_pub.get_subscription_count() > 0 and drv.js_pub.get_subscription_count() > 0
            and node._joint_pub.get_subscription_count() > 0 and node._diag_pub.get_subscription_count() > 0)


# --- the real ONNX path --------------------------------------------------------------------

def test_tiny_onnx_model_end_to_end(make_node, tiny_model):
    node, drv = make_node({"model_path": str(tiny_model), "onnx_threads": 1}, estimator=None, extra=True)
    assert node.ready, node.setup_error
    t0 = 1000.0
    for k in range(4):
        t = t0 + 0.05 * k
        est = drv.frame(t, np.zeros(6))
        assert est is not None, f"no estimate for frame {k}"
        assert list(est.name) == J and est.header.stamp == to_time(t)
        assert len(est.position) == 6 and np.all(np.isfinite(est.position))
    arr = drv.wait_diag(lambda a: values(status(a, "pipeline")).get("frames processed") == "4")
    assert arr is not None
    assert [s.name for s in arr.status] == STATUS_NAMES
    for s in arr.status:
        assert isinstance(s.level, bytes) and len(s.level) == 1 and s.level in (OK, WARN, ERROR, STALE)
        assert s.hardware_id == node.params["hardware_id"] and s.message
    pipe = values(status(arr, "pipeline"))
    assert status(arr, "pipeline").level == OK, status(arr, "pipeline").message
    assert pipe["model"] == "tiny"
    for key in ("image rate (Hz)", "joint_states rate (Hz)", "processing rate (Hz)", "latency p50 (ms)",
                "frames dropped (busy)", "onnx p50 (ms)", "fit p50 (ms)", "wait p50 (ms)"):
        assert key in pipe
    a1 = values(status(arr, "joint_a1"))
    assert a1["warn threshold (deg)"] == f"{node.params['warn_threshold_deg'][0]:.3f}"
    assert a1["error threshold (deg)"] == f"{node.params['error_threshold_deg'][0]:.3f}"
    for key in ("encoder (deg)", "estimate (deg)", "discrepancy (deg)", "confidence"):
        assert key in a1
    assert status(arr, "joint_a1").level in (OK, WARN)  # never ERROR on a near-home tiny model
    assert drv.wait_until(lambda: drv.debug and drv.points)
    dbg, pts = drv.debug[-1], drv.points[-1]
    assert (dbg.width, dbg.height, dbg.encoding) == (640, 480, "rgb8") and len(dbg.data) == 640 * 480 * 3
    assert pts.header.frame_id == "base_link" and pts.width == len(node.estimator.metadata.keypoints)
    assert [f.name for f in pts.fields] == ["x", "y", "z", "kept"] and len(pts.data) == 16 * pts.width


# --- encoder fault --------------------------------------------------------------------------

def test_constant_offset_raises_error_on_that_joint_only_and_clears(make_node):
    pers, clear = 0.3, 0.3
    node, drv = make_node({"persistence_s": pers, "clear_time_s": clear, "diagnostics_period_s": 30.0,
                           "warn_threshold_deg": [3.0, 3.0, 4.0, 6.0, 6.0, 12.0],  # 10 deg on a3 is an ERROR
                           "error_threshold_deg": [6.0, 6.0, 8.0, 12.0, 12.0, 25.0]})
    t0, t_on, t_off, dt = 2000.0, 2000.5, 2001.5, 0.05
    for k in range(int(2.6 / dt)):
        t = t0 + k * dt
        q = motion(t)
        enc = q.copy()
        if t_on <= t < t_off:
            enc[2] += np.radians(10.0)
        assert drv.frame(t, enc) is not None
    assert drv.wait_until(lambda: False, 0.3) is False  # let the last diagnostics arrive
    seq = []  # (image stamp, a3 level) of every array: with a 30 s period, these are the level changes
    for arr in drv.diags:
        for s in arr.status[:6]:
            if s.name != "armpose_estimator: joint_a3":
                assert s.level in (OK, STALE), f"{s.name} {s.level} {s.message}"
        a3 = status(arr, "joint_a3")
        st = values(a3)["image stamp (s)"]
        seq.append((float(st) if st != "nan" else None, a3.level))
    errors = [t for t, lv in seq if lv == ERROR]
    assert errors, seq
    assert t_on + pers - 1e-6 <= errors[0] <= t_on + pers + dt + 1e-6
    after = [t for t, lv in seq if lv == OK and t is not None and t > errors[0]]
    assert after, seq
    assert t_off + clear - 1e-6 <= after[0] <= t_off + clear + dt + 1e-6
    err_status = next(status(a, "joint_a3") for a in drv.diags if status(a, "joint_a3").level == ERROR)
    v = values(err_status)
    assert float(v["discrepancy (deg)"]) == pytest.approx(10.0, abs=0.01)
    assert "ERROR threshold exceeded" in err_status.message and v["checked"] == "true"
    # a sure estimate with an encoder value at every image: the joint is watched all the time
    assert float(v["checked at WARN, last 10 s (%)"]) > 90.0 and float(v["checked at ERROR, last 10 s (%)"]) > 90.0
    assert node.counts["dropped"] == 0


# --- pairing by stamp, name mapping ---------------------------------------------------------

def test_pairs_by_image_stamp_with_name_mapping(make_node):
    enc_names = [f"kr6/{j}" for j in J]
    node, drv = make_node({"encoder_joint_names": enc_names, "sync_tolerance_s": 0.05})
    t0 = 3000.0
    # a ramp on a1: 10 deg/s; published in reversed name order with an extra joint
    for k in range(6):
        ts = t0 + 0.02 * k
        q = np.radians([10.0 * (ts - t0), 1, 2, 3, 4, 5])
        drv.send_joints(ts, [0.123] + list(q[::-1]), names=["gripper"] + enc_names[::-1])
    assert drv.send_image(t0 + 0.05) is not None  # between the samples at +0.04 and +0.06
    arr = drv.wait_diag(lambda a: values(status(a, "joint_a1"))["image stamp (s)"] == f"{t0 + 0.05:.6f}")
    assert arr is not None
    assert float(values(status(arr, "joint_a1"))["encoder (deg)"]) == pytest.approx(0.5, abs=1e-3)
    for i in range(1, 6):
        assert float(values(status(arr, J[i]))["encoder (deg)"]) == pytest.approx(i, abs=1e-3)
    # an image with no encoder sample within the tolerance: estimated, not compared
    est = drv.send_image(t0 + 0.5)
    assert est is not None and est.header.stamp == to_time(t0 + 0.5)
    arr = drv.wait_diag(pipeline_has("image not compared", WARN))
    assert arr is not None and "older than the image" in status(arr, "pipeline").message
    assert node.counts["not_compared"] == 1


# --- newest image only ----------------------------------------------------------------------

def test_frames_arriving_while_busy_are_dropped_and_counted(make_node):
    node, drv = make_node(delay=0.12)
    t0 = 4000.0
    for k in range(8):
        drv.send_joints(t0 + 0.01 * k, np.zeros(6))
        drv.send_image(t0 + 0.01 * k, wait=False)
        time.sleep(0.01)
    last = to_time(t0 + 0.07)
    assert drv.wait_until(lambda: any(e.header.stamp == last for e in drv.estimates), 5.0)
    assert node.counts["processed"] <= 4 and node.counts["dropped"] >= 3
    assert node.counts["processed"] + node.counts["dropped"] <= 8
    assert max(node._latency._v) < 0.5  # bounded: never a queue of frames
    arr = drv.wait_diag(lambda a: int(values(status(a, "pipeline"))["frames dropped (busy)"]) >= 3)
    assert arr is not None


class WarmingLookupEstimator(LookupEstimator):
    """The lookup double with a warm-up that takes ``warm_s`` (the real one compiles the fit on a first start)."""

    def __init__(self, robot, camera, warm_s: float):
        super().__init__(robot, camera)
        self.warm_s, self.warmed_at, self.first_estimate_at = warm_s, None, None

    def warm_up(self):
        time.sleep(self.warm_s)
        self.warmed_at = time.monotonic()
        return self.warm_s

    def estimate(self, image_rgb, stamp=None):
        if self.first_estimate_at is None:
            self.first_estimate_at = time.monotonic()
        return super().estimate(image_rgb, stamp)


def test_the_warm_up_runs_before_the_first_frame_and_is_reported(make_node, robot_and_camera):
    est = WarmingLookupEstimator(*robot_and_camera, warm_s=1.5)
    node, drv = make_node(estimator=est)
    t0 = 4500.0
    drv.send_joints(t0, np.zeros(6))
    drv.send_image(t0, wait=False)
    arr = drv.wait_diag(pipeline_has("compiling the pose fit", DiagnosticStatus.STALE), 3.0)
    assert arr is not None, "the warm-up is not on the pipeline status"
    assert drv.wait_until(lambda: any(e.header.stamp == to_time(t0) for e in drv.estimates), 5.0)
    assert est.first_estimate_at >= est.warmed_at  # the image waited for the warm-up, it was not lost
    assert node.counts["processed"] == 1
    assert drv.wait_diag(lambda a: "compiling" not in status(a, "pipeline").message, 3.0) is not None


def _tagged_image(drv, tag):
    img = drv.image.copy()
    img[0, 0, 0] = tag  # the staged double reads it back to name the frame
    return encode_rgb(img)[0]


def test_pipelined_stages_overlap_in_two_threads_and_keep_frame_order(make_node, robot_and_camera):
    est = StagedLookupEstimator(*robot_and_camera, stage_s=0.05)
    node, drv = make_node({"scheduling": "pipelined"}, estimator=est)
    assert node.scheduler.mode == "pipelined" and len(node._workers) == 2
    t0 = 5000.0
    for k in range(6):  # one frame every 60 ms: each stage (50 ms) keeps up, the two together (100 ms) would not
        drv.send_joints(t0 + 0.06 * k, np.zeros(6))
        drv.send_image(t0 + 0.06 * k, data=_tagged_image(drv, k + 1), wait=False)
        time.sleep(0.06)
    last = to_time(t0 + 0.3)
    assert drv.wait_until(lambda: any(e.header.stamp == last for e in drv.estimates), 5.0)
    stamps = [e.header.stamp.sec + 1e-9 * e.header.stamp.nanosec for e in drv.estimates]
    assert stamps == sorted(stamps) and len(stamps) == 6 and node.counts["dropped"] == 0
    first = {tag: (a, b, th) for st, tag, a, b, th in est.log if st == "first"}
    second = {tag: (a, b, th) for st, tag, a, b, th in est.log if st == "second"}
    assert {th for _, _, th in first.values()} == {"armpose_estimator_worker"}
    assert {th for _, _, th in second.values()} == {"armpose_estimator_second"}
    # the first stage of a frame ran while the frame before was in its second stage
    overlapping = [k for k in range(2, 7) if first[k][0] < second[k - 1][1]]
    assert len(overlapping) >= 3, est.log


def test_pipelined_busy_second_stage_drops_images_not_first_stages_and_reports_a_failed_one(make_node,
                                                                                         robot_and_camera):
    est = StagedLookupEstimator(*robot_and_camera, stage_s=0.02, fail_first_on={2})
    est.delay = 0.15  # the second stage is the slow one
    node, drv = make_node({"scheduling": "pipelined"}, estimator=est)
    t0 = 6000.0
    for k in range(8):
        drv.send_joints(t0 + 0.03 * k, np.zeros(6))
        drv.send_image(t0 + 0.03 * k, data=_tagged_image(drv, k + 1), wait=False)
        time.sleep(0.03)
    last = to_time(t0 + 0.21)
    assert drv.wait_until(lambda: any(e.header.stamp == last for e in drv.estimates), 5.0)
    c = node.counts  # the estimate is published before the frame is counted
    assert drv.wait_until(lambda: c["processed"] + c["dropped"] + c["failed"] == 8, 2.0), c
    assert c["dropped"] >= 2 and c["failed"] == 1
    # every first stage started only after the second worker had taken the one before: none computed to wait
    firsts = sorted((a, tag) for st, tag, a, _, _ in est.log if st == "first")
    second_start = {tag: a for st, tag, a, _, _ in est.log if st == "second"}
    assert len(firsts) == node.counts["processed"] >= 3
    for (_, prev), (start, _) in zip(firsts[:-1], firsts[1:], strict=True):
        assert start >= second_start[prev] - 0.005, est.log
    arr = drv.wait_diag(lambda a: "first stage refuses image 2" in values(status(a, "pipeline")).get(
        "problem: estimate", ""))
    assert arr is not None and status(arr, "pipeline").level == WARN


def test_sequential_runs_one_frame_at_a_time(make_node, robot_and_camera):
    est = StagedLookupEstimator(*robot_and_camera, stage_s=0.0)
    node, drv = make_node({"scheduling": "sequential"}, estimator=est)
    assert node.scheduler.mode == "sequential" and len(node._workers) == 1
    assert drv.frame(7000.0, np.zeros(6)) is not None
    assert est.log == []  # estimate() in one call, not the stages
    assert values(status(drv.wait_diag(lambda a: True), "pipeline"))["scheduling"] == "sequential: one frame at a time"


class WholeFrameLookupEstimator(StagedLookupEstimator):
    """The staged double whose one-call estimate() takes both stages' time, as the real estimator's does."""

    def estimate(self, image_rgb, stamp=None):
        t0 = time.monotonic()
        time.sleep(2 * self.stage_s)
        est = LookupEstimator.estimate(self, image_rgb, stamp)
        self._record("whole", float(image_rgb[0, 0, 0]), t0)
        return est

    def second_stage(self, first, stamp=None):
        t0 = time.monotonic()
        time.sleep(self.stage_s)
        est = LookupEstimator.estimate(self, first, stamp)
        self._record("second", float(first[0, 0, 0]), t0)
        return est


def test_auto_scheduling_pipelines_while_images_are_dropped_and_goes_back(make_node, robot_and_camera):
    from armpose_ros.scheduling import Scheduler, SchedulerConfig

    est = WholeFrameLookupEstimator(*robot_and_camera, stage_s=0.04)
    node, drv = make_node({"scheduling": "auto"}, estimator=est)
    assert node.scheduler.mode == "auto" and len(node._workers) == 2
    node.scheduler = Scheduler("auto", SchedulerConfig(window=10, max_drops=2, retry_s=1.5))
    t0, tag = 8000.0, 0

    def send(n, period):
        nonlocal t0, tag
        for _ in range(n):
            tag += 1
            drv.send_joints(t0, np.zeros(6))
            drv.send_image(t0, data=_tagged_image(drv, tag), wait=False)
            t0 += period
            time.sleep(period)

    # one image every 50 ms: a frame at a time (80 ms) drops images, pipelined (40 + 40 ms) keeps up
    send(24, 0.05)
    assert node.scheduler.pipelined and node.scheduler.switches == 1
    piped = [t for st, t, *_ in est.log if st == "second"]
    assert len(piped) >= 10  # most of the frames after the switch
    # then one every 120 ms: after retry_s pipelined, one frame at a time again, and it stays
    send(14, 0.12)
    assert drv.wait_until(lambda: node.counts["processed"] + node.counts["dropped"] == tag, 2.0), node.counts
    assert not node.scheduler.pipelined and node.scheduler.switches == 2
    last = [(st, t) for st, t, *_ in est.log][-4:]
    assert all(st == "whole" for st, _ in last), last
    stamps = [e.header.stamp.sec + 1e-9 * e.header.stamp.nanosec for e in drv.estimates]
    assert stamps == sorted(stamps)  # frames finished in order across both switches
    tags = [t for st, t, *_ in est.log if st in ("whole", "second")]
    assert tags == sorted(tags) and len(tags) == node.counts["processed"]
    arr = drv.wait_diag(lambda a: "2 switches" in values(status(a, "pipeline"))["scheduling"])
    assert values(status(arr, "pipeline"))["scheduling"] == "auto: one frame at a time now, 2 switches"


def test_an_unknown_parameter_is_reported_not_ignored_silently(make_node):
    node, drv = make_node({"pipelined": True})  # the old name of scheduling
    assert drv.frame(9000.0, np.zeros(6)) is not None  # it runs (with images, the status is not STALE)
    arr = drv.wait_diag(pipeline_has("unknown parameter pipelined ignored", WARN))
    assert arr is not None


def test_an_unknown_scheduling_is_reported_and_auto_used(make_node, robot_and_camera):
    node, drv = make_node({"scheduling": "fastest"}, estimator=StagedLookupEstimator(*robot_and_camera))
    assert node.scheduler.mode == "auto"
    assert drv.frame(9100.0, np.zeros(6)) is not None
    arr = drv.wait_diag(pipeline_has("scheduling 'fastest' is not one of auto, sequential, pipelined", WARN))
    assert arr is not None


# --- bad input: a diagnostic each, and the node goes on --------------------------------------

@pytest.fixture(scope="module")
def shared(ros, robot_and_camera):
    """One node for the bad-input tests; its stamps keep increasing from test to test."""
    ctx, ex = ros
    k = next(_ns)
    ns, hwid = f"/t{k}", f"test_arm_{k}"
    est = LookupEstimator(*robot_and_camera)
    node = EstimatorNode(est, context=ctx, namespace=ns, parameter_overrides=[
        Parameter("hardware_id", value=hwid), Parameter("diagnostics_period_s", value=0.2),
        Parameter("input_problem_hold_s", value=2.0),
        Parameter("encoder_timeout_s", value=30.0), Parameter("image_timeout_s", value=30.0)])
    drv = Driver(ctx, ns, hwid)
    ex.add_node(node)
    ex.add_node(drv.node)
    end = time.monotonic() + 10
    while not _matched(node, drv):
        assert time.monotonic() < end, "the driver and the node did not match"
        time.sleep(0.01)
    state = {"t": 5000.0, "node": node, "drv": drv, "est": est}
    yield state
    ex.remove_node(node)
    ex.remove_node(drv.node)
    node.destroy_node()
    drv.node.destroy_node()


def _tick(sh, dt=0.05):
    sh["t"] += dt
    return sh["t"]


def _goes_on(sh):
    t = _tick(sh)
    est = sh["drv"].frame(t, motion(t))
    assert est is not None and est.header.stamp == to_time(t), "the node stopped estimating"


BAD_IMAGES = {
    "unsupported_encoding": (dict(encoding="yuv422", step=1280, data=bytes(1280 * 480)),
                             "unsupported image encoding 'yuv422'"),
    "16_bit_encoding": (dict(encoding="16UC1", step=1280, data=bytes(1280 * 480)),
                        "unsupported image encoding '16UC1'"),
    "size_mismatch": (dict(width=320, height=240, step=960, data=bytes(960 * 240)),
                      "image is 320x240, but the camera calibration is 640x480"),
    "data_shorter_than_step_x_height": (dict(step=1920, data=bytes(1920 * 479)),
                                        "image data has 919680 bytes, but step x height"),
    "step_too_small": (dict(step=1000, data=bytes(1000 * 480)), "step 1000 is less than"),
}


@pytest.mark.parametrize("kind", list(BAD_IMAGES))
def test_bad_image_is_reported_and_the_node_goes_on(shared, kind):
    drv, node = shared["drv"], shared["node"]
    kw, text = BAD_IMAGES[kind]
    n, rejected = len(drv.diags), node.counts["images_rejected"]
    drv.send_image(_tick(shared), wait=False, **kw)
    arr = drv.wait_diag(pipeline_has(text, WARN), since=n)
    assert arr is not None, f"no diagnostic saying '{text}'"
    assert status(arr, "pipeline").level == WARN
    assert node.counts["images_rejected"] == rejected + 1
    _goes_on(shared)


@pytest.mark.parametrize("encoding,pad,big_endian", [("bgr8", 64, 1), ("rgba8", 12, 0), ("mono8", 3, 1),
                                                     ("rgb8", 2, 1)])
def test_row_padding_and_big_endian_are_decoded_correctly(shared, encoding, pad, big_endian):
    drv, est = shared["drv"], shared["est"]
    ch = {"bgr8": 3, "rgba8": 4, "mono8": 1, "rgb8": 3}[encoding]
    data, step = encode_rgb(drv.image, encoding, step=640 * ch + pad)
    t = _tick(shared)
    drv.send_joints(t, motion(t))
    assert drv.send_image(t, encoding=encoding, step=step, data=data, is_bigendian=big_endian) is not None
    expected = drv.image
    if encoding == "mono8":
        import cv2
        expected = np.repeat(cv2.cvtColor(drv.image, cv2.COLOR_RGB2GRAY)[..., None], 3, axis=2)
    np.testing.assert_array_equal(est.last_image, expected)


BAD_JOINTS = {
    "nan_position": (lambda t: (t, J, [0.0, np.nan, 0, 0, 0, 0]), "non-finite joint_states position(s): joint_a2=nan"),
    "inf_position": (lambda t: (t, J, [0.0, 0, 0, 0, np.inf, 0]), "joint_a5=inf"),
    "missing_names": (lambda t: (t + 0.6, J[:4], [0.0] * 4), "joint_states lacks joint(s) joint_a5, joint_a6"),
    "duplicate_names": (lambda t: (t, J + ["joint_a1"], [0.0] * 7),
                        "duplicate joint name(s) in joint_states: joint_a1"),
    "zero_stamp": (lambda t: (0.0, J, [0.0] * 6), "joint_states header.stamp is zero"),
    "stamp_backwards": (lambda t: (t - 0.2, J, [0.0] * 6), "joint_states stamp went backwards"),
}


@pytest.mark.parametrize("kind", list(BAD_JOINTS))
def test_bad_joint_states_are_reported_and_the_node_goes_on(shared, kind):
    drv, node = shared["drv"], shared["node"]
    make, text = BAD_JOINTS[kind]
    _goes_on(shared)  # a good sample at the current stamp first
    n = len(drv.diags)
    stamp, names, pos = make(_tick(shared, 0.02))  # after the last good sample
    m = JointState()
    m.header.stamp = to_time(stamp)
    m.name, m.position = list(names), [float(v) for v in pos]
    drv.js_pub.publish(m)
    shared["t"] = max(shared["t"], stamp)
    arr = drv.wait_diag(pipeline_has(text, WARN), since=n)
    assert arr is not None, f"no diagnostic saying '{text}'"
    _goes_on(shared)
    assert node.ready


def test_image_stamp_zero_is_estimated_not_compared(shared):
    drv = shared["drv"]
    n = len(drv.diags)
    est = drv.send_image(0.0)
    assert est is not None and est.header.stamp == to_time(0.0)
    assert drv.wait_diag(pipeline_has("image header.stamp is zero", WARN), since=n) is not None
    _goes_on(shared)


def test_image_stamp_going_backwards_is_reported(shared):
    drv = shared["drv"]
    _goes_on(shared)
    n = len(drv.diags)
    t = shared["t"] - 1.0
    drv.send_joints(t, motion(t))
    assert drv.send_image(t) is not None
    assert drv.wait_diag(pipeline_has("image stamp went backwards by 1.000 s", WARN), since=n) is not None
    _goes_on(shared)


# --- STALE ------------------------------------------------------------------------------------

def test_no_encoder_data_for_a_while_is_stale(make_node):
    node, drv = make_node({"encoder_timeout_s": 0.3})
    t = 6000.0
    assert drv.frame(t, motion(t)) is not None
    assert drv.wait_diag(lambda a: status(a, "joint_a1").level == OK) is not None
    n = len(drv.diags)
    end = time.monotonic() + 0.6
    while time.monotonic() < end:  # images keep coming, the encoders went silent
        t += 0.05
        assert drv.send_image(t) is not None
        time.sleep(0.03)
    arr = drv.wait_diag(lambda a: all(s.level == STALE for s in a.status[:6]), since=n)
    assert arr is not None
    assert "no encoder data (joint_states) for" in status(arr, "joint_a4").message
    assert status(arr, "pipeline").level == WARN and "no encoder data" in status(arr, "pipeline").message
    n = len(drv.diags)
    t += 0.05
    assert drv.frame(t, motion(t)) is not None  # encoders back: compared again
    arr = drv.wait_diag(lambda a: all(s.level == OK for s in a.status[:6]), since=n)
    assert arr is not None and "no encoder data" not in status(arr, "pipeline").message


def test_no_images_for_a_while_is_stale(make_node):
    node, drv = make_node({"image_timeout_s": 0.3})
    arr = drv.wait_diag(lambda a: True)
    assert status(arr, "pipeline").level == STALE and "no image received yet" in status(arr, "pipeline").message
    t = 7000.0
    assert drv.frame(t, motion(t)) is not None
    assert drv.wait_diag(lambda a: status(a, "pipeline").level == OK) is not None
    n = len(drv.diags)
    arr = drv.wait_diag(lambda a: status(a, "pipeline").level == STALE, since=n, timeout=3.0)
    assert arr is not None
    assert f"no images on {node._image_sub.topic_name} for" in status(arr, "pipeline").message
    assert all(s.level == STALE and "no images for" in s.message for s in arr.status[:6])


# --- the node starts, reports ERROR and says why ------------------------------------------------

def _other_robot(tmp_path, tiny_model):
    onnx = tmp_path / "other.onnx"
    shutil.copy(tiny_model, onnx)
    d = json.loads(tiny_model.with_suffix(".json").read_text())
    d["robot"]["name"] = "ur5e"
    onnx.with_suffix(".json").write_text(json.dumps(d))
    return {"model_path": str(onnx)}


def _bad_camera(tmp_path, tiny_model):
    p = tmp_path / "camera.yaml"
    p.write_text("image_width: [640\n")
    return {"camera_config": str(p), "model_path": str(tiny_model)}


SETUP_ERRORS = {
    "model_missing": (lambda tmp, m: {"model_path": str(tmp / "kr6r900sixx.onnx")}, "model file not found"),
    "model_for_another_robot": (_other_robot, "is for robot 'ur5e', expected 'kuka_kr6r900sixx'"),
    "camera_config_unreadable": (_bad_camera, "camera config unreadable"),
    "camera_config_missing": (lambda tmp, m: {"camera_config": str(tmp / "nope.yaml")}, "camera config not found"),
    "bad_thresholds": (lambda tmp, m: {"model_path": str(m), "warn_threshold_deg": [3.0, 3.0, 4.0]},
                       "warn_deg needs 6 values"),
}


@pytest.mark.parametrize("kind", list(SETUP_ERRORS))
def test_setup_error_starts_reports_error_and_says_why(make_node, tmp_path, tiny_model, kind):
    make, text = SETUP_ERRORS[kind]
    node, drv = make_node(make(tmp_path, tiny_model), estimator=None)
    assert not node.ready and text in node.setup_error
    arr = drv.wait_diag(lambda a: status(a, "pipeline").level == ERROR)
    assert arr is not None
    assert text in status(arr, "pipeline").message and status(arr, "pipeline").level == DiagnosticStatus.ERROR
    assert all(s.level == STALE for s in arr.status[:6])
    drv.send_image(1.0, wait=False)  # images are refused, not a crash
    n = len(drv.diags)
    arr = drv.wait_diag(lambda a: values(status(a, "pipeline"))["images rejected"] == "1", since=n)
    assert arr is not None and status(arr, "pipeline").level == ERROR


def test_parameters_are_declared_with_descriptions_and_int_for_float_is_accepted(make_node):
    node, _drv = make_node({"persistence_s": 1, "warn_threshold_deg": [3, 3, 4, 6, 6, 12]}, wait_match=False)
    assert node.ready and node.params["persistence_s"] == 1.0
    assert node.monitor.config.warn_deg == (3.0, 3.0, 4.0, 6.0, 6.0, 12.0)
    for name in ("model_path", "camera_config", "encoder_joint_names", "sync_tolerance_s", "error_threshold_deg",
                 "persistence_s", "clear_time_s", "min_confidence", "diagnostics_period_s", "onnx_threads",
                 "overlap_fovea", "image_reliability", "publish_debug_image", "publish_points"):
        d = node.describe_parameter(name)
        assert d.description and d.read_only


def test_best_effort_camera_with_a_reliable_subscription_is_reported(make_node):
    node, drv = make_node()
    pub = drv.node.create_publisher(Image, "image", QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT))
    try:
        arr = drv.wait_diag(pipeline_has("incompatible QoS (RELIABILITY"), timeout=5.0)
        assert arr is not None and "image_reliability: best_effort" in values(status(arr, "pipeline"))[
            "problem: image_qos"]
    finally:
        drv.node.destroy_publisher(pub)


# --- the bad-input table of docs/node.md: every row through the node's topics -------------------

def bad_input_table() -> list[tuple[str, str, str]]:
    """(topic, kind, diagnostic) of each row of docs/node.md's bad-input table."""
    from pathlib import Path
    text = (Path(__file__).resolve().parent.parent / "docs" / "node.md").read_text()
    lines = text.split("<!-- bad-input table: test/test_node.py reads it -->", 1)[1].strip().splitlines()
    rows = []
    for line in lines[2:]:
        if not line.startswith("|"):
            break
        cells = [c.strip() for c in line.strip().strip("|").split(" | ")]
        rows.append((cells[0], cells[1].strip("`"), cells[4].strip("`")))
    return rows


def _js(drv, stamp, names, pos):
    m = JointState()
    m.header.stamp = to_time(stamp)
    m.name, m.position = list(names), [float(v) for v in pos]
    drv.js_pub.publish(m)


def _send_bad(sh, topic, kind):
    """Send one message of this kind (after a good frame); returns nothing, moves the shared stamp on."""
    drv = sh["drv"]
    row, img = 1920, bytes(1920 * 480)
    images = {"unsupported_encoding": dict(encoding="yuv422", step=1280, data=bytes(1280 * 480)),
              "bad_size": dict(width=0, step=0, data=b""),
              "size_mismatch": dict(width=320, height=240, step=960, data=bytes(960 * 240)),
              "bad_endianness": dict(is_bigendian=2, data=img),
              "bad_step": dict(step=1000, data=bytes(1000 * 480)),
              "short_data": dict(step=row, data=bytes(row * 479)),
              "long_data": dict(step=row, data=bytes(row * 481))}
    last = sh["t"]  # the stamp of the last good frame
    t = _tick(sh, 0.02)
    if topic == "image" and kind in images:
        drv.send_image(t, wait=False, **images[kind])
    elif (topic, kind) == ("image", "zero_stamp"):
        assert drv.send_image(0.0) is not None
    elif (topic, kind) == ("image", "stamp_backwards"):
        drv.send_joints(last - 1.0, motion(last - 1.0))
        assert drv.send_image(last - 1.0) is not None
    elif (topic, kind) == ("sync", "no_encoder_at_image"):
        drv.send_joints(t, motion(t))
        buf, end = sh["node"].buffer, time.monotonic() + 5.0  # the sample is in before the image (two topics race)
        while (buf.newest_stamp or 0.0) < t - 1e-6 and time.monotonic() < end:
            time.sleep(0.005)
        sh["t"] = t + 0.5
        assert drv.send_image(sh["t"]) is not None
    else:
        js = {"zero_stamp": (0.0, J, [0.0] * 6), "length_mismatch": (t, J, [0.0] * 3),
              "unknown_names": (t, [f"a{i}" for i in range(1, 7)], [0.0] * 6),
              "missing_joints": (t + 0.6, J[:4], [0.0] * 4), "duplicate_names": (t, J + ["joint_a1"], [0.0] * 7),
              "nonfinite_position": (t, J, [0.0, np.nan, 0, 0, 0, 0]),
              "stamp_backwards": (last + 0.01 - 0.2, J, [0.0] * 6),
              "clock_reset": (last + 0.01 - 5.0, J, [0.0] * 6)}[kind]  # from the newest sample
        if kind == "length_mismatch":
            m = JointState()
            m.header.stamp = to_time(t)
            m.name, m.position = list(J), [0.0] * 3
            drv.js_pub.publish(m)
        else:
            _js(drv, *js)
        sh["t"] = max(sh["t"], js[0])


def test_the_bad_input_table_lists_every_kind():
    from armpose_ros.inputs import REJECTIONS

    rows = bad_input_table()
    assert len(rows) == len(REJECTIONS) and {(t, k) for t, k, _ in rows} == set(REJECTIONS)


@pytest.mark.parametrize("topic,kind,diagnostic", bad_input_table(), ids=lambda v: str(v)[:30])
def test_each_row_of_the_bad_input_table_gives_its_diagnostic(shared, topic, kind, diagnostic):
    drv, node = shared["drv"], shared["node"]
    _goes_on(shared)  # a good frame first: the stamps are the shared node's
    n = len(drv.diags)
    _send_bad(shared, topic, kind)
    arr = drv.wait_diag(lambda a: status(a, "pipeline").level == WARN and diagnostic in status(a, "pipeline").message,
                        since=n)
    assert arr is not None, f"no pipeline WARN saying '{diagnostic}'; last: {status(drv.diags[-1], 'pipeline').message}"
    v = values(status(arr, "pipeline"))
    assert v["state"] == "input_problem" and diagnostic in v[f"rejected {topic}: {kind}"], v
    _goes_on(shared)
    assert node.ready


# --- bad input that lasts: the reason stays, "no data" is not said ----------------------------------

def test_images_that_keep_arriving_rejected_say_why_not_no_images(make_node):
    node, drv = make_node({"image_timeout_s": 0.3})
    t = 8000.0
    assert drv.frame(t, motion(t)) is not None
    n = len(drv.diags)
    yuv = array.array("B", bytes(1280 * 480))  # (bytes are checked byte by byte with ROS_PYTHON_CHECK_FIELDS)
    end, sent = time.monotonic() + 1.0, 0
    while time.monotonic() < end:
        t += 0.05
        drv.send_joints(t, motion(t))
        drv.send_image(t, wait=False, encoding="yuv422", step=1280, data=yuv)
        sent += 1
        time.sleep(0.03)
    arr = drv.wait_diag(lambda a: values(status(a, "pipeline"))["state"] == "images_rejected", since=n)
    assert arr is not None, [status(a, "pipeline").message for a in drv.diags[n:]]
    pipe = status(arr, "pipeline")
    assert pipe.level == ERROR and "but none is usable for" in pipe.message
    assert "unsupported image encoding 'yuv422'" in pipe.message
    assert all(s.level == STALE and "no usable image for" in s.message and "yuv422" in s.message
               for s in arr.status[:6])
    assert not any("no images" in s.message for a in drv.diags[n:] for s in a.status)
    count = int(values(pipe)["rejected image: unsupported_encoding"].split(",")[0])
    assert 5 <= count <= sent, (count, sent)


@pytest.mark.parametrize("kind", ["nonfinite_position", "unknown_names", "length_mismatch"])
def test_unusable_joint_states_at_100_hz_keep_their_reason(make_node, kind):
    node, drv = make_node({"encoder_timeout_s": 0.3})
    t = 8100.0
    assert drv.frame(t, motion(t)) is not None
    n = len(drv.diags)
    bad = {"nonfinite_position": (J, [np.nan] * 6), "unknown_names": ([f"kr6_{j}" for j in J], [0.0] * 6),
           "length_mismatch": (J, [0.0] * 3)}[kind]
    end = time.monotonic() + 1.0
    k = 0
    while time.monotonic() < end:
        k += 1
        m = JointState()
        m.header.stamp = to_time(t + 0.01 * k)
        m.name, m.position = list(bad[0]), [float(v) for v in bad[1]]
        drv.js_pub.publish(m)
        if k % 3 == 0:
            drv.send_image(t + 0.01 * k, wait=False)
        time.sleep(0.01)
    reason = {"nonfinite_position": "joint_a1=nan", "unknown_names": "set the encoder_joint_names parameter",
              "length_mismatch": "joint_states has 3 positions for 6 names"}[kind]
    arr = drv.wait_diag(lambda a: values(status(a, "pipeline"))["state"] == "encoder_rejected", since=n)
    assert arr is not None, [status(a, "pipeline").message for a in drv.diags[n:]]
    pipe = status(arr, "pipeline")
    assert pipe.level == WARN and "no usable encoder data on" in pipe.message and reason in pipe.message
    assert all(s.level == STALE and "no usable encoder data for" in s.message and reason in s.message
               for s in arr.status[:6])
    assert drv.diags[-1] is not None and reason in status(drv.diags[-1], "pipeline").message  # still, at the end


def test_before_the_first_frame_the_pipeline_is_not_running_at_zero_hz(make_node):
    node, drv = make_node({"diagnostics_period_s": 0.05}, delay=1.0)
    t = 8200.0
    drv.send_joints(t, motion(t))
    drv.send_image(t, wait=False)
    arr = drv.wait_diag(lambda a: "no frame processed yet" in status(a, "pipeline").message, timeout=3.0)
    assert arr is not None and status(arr, "pipeline").level == STALE
    assert drv.wait_until(lambda: drv.estimates, timeout=5.0)
    assert not any("running at 0.0 Hz" in status(a, "pipeline").message for a in drv.diags)


def test_the_published_estimate_is_wrapped(make_node):
    """One pose, one value on ~/joint_states: joint 6 read as 350 deg is published as -10 deg."""
    node, drv = make_node()
    t = 9100.0
    q = np.array(motion(t), float)
    q[5] = np.radians(350.0)
    node.estimator.table[round(t, 6)] = q
    js = drv.frame(t, motion(t))
    assert js is not None
    assert np.degrees(js.position[5]) == pytest.approx(-10.0)
    assert all(-np.pi <= p < np.pi for p in js.position)
