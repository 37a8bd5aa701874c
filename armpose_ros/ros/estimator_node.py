"""``ros2 run armpose_ros estimator``: the thin rclpy node around the pure estimator core.

Subscribes ``image`` (sensor_msgs/Image) and ``joint_states`` (sensor_msgs/JointState);
publishes ``~/joint_states`` (the camera's estimate), ``/diagnostics`` (one status per joint
and one for the pipeline), ``~/debug_image`` (the operator view) and ``~/points`` (the
predicted cloud, PointCloud2 in the base frame).  See the README's "Estimator node" section.

Threading: the image callback only stores the newest image (replacing, and counting as
dropped, one that was not processed yet); a worker thread estimates, so the executor stays
free for joint states and timers and latency never piles up.  Pipelined: two workers, the
first network of the newest frame in one while the fovea and fit of the frame before run in the
other; the first takes the newest image once the second has taken the frame before it, so both
cores work on a CPU too slow for one frame per camera period.  ``scheduling: auto`` (default)
runs one frame at a time, the lower latency, and pipelines while images are being dropped
(:mod:`armpose_ros.scheduling`).  Every
failure of one input is caught, reported on the pipeline status and logged (throttled); the
node goes on.
"""
from __future__ import annotations

import math
import threading
import time
import traceback
from dataclasses import dataclass

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
from rcl_interfaces.msg import ParameterDescriptor
from rclpy.event_handler import SubscriptionEventCallbacks
from rclpy.exceptions import InvalidParameterTypeException
from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor
from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy, qos_policy_name_from_kind
from sensor_msgs.msg import Image, JointState, PointCloud2, PointField

from ..camera import CameraModel
from ..dds import use_package_dds_profile
from ..estimator import Estimator, ModelError
from ..fitting import DEFAULT_ANGLE_TOLERANCE
from ..image_decode import ImageDecodeError, byte_array, decode_msg
from ..inputs import InputLog, joint_stale, pipeline_state
from ..kinematics import wrap_angle
from ..monitor import (
    COVERAGE_WINDOW_S,
    Check,
    FaultMonitor,
    JointReport,
    Level,
    MonitorConfig,
    RaisedBy,
    RateMeter,
    Window,
)
from ..params import NODE_NAME, PARAMETERS
from ..paths import SOURCE_ROOT, data_file, share_dir
from ..scheduling import MODES as SCHEDULING_MODES
from ..scheduling import Scheduler
from ..sync import EncoderBuffer

DEFAULT_MODEL = ("models", "kr6r900sixx.onnx")
DEFAULT_CAMERA = ("config", "camera.yaml")
# wait: arrival to a worker taking it; seeded: the fit from the encoder's pose, after the estimate is published
STAGES = ("wait", "decode", "preprocess", "onnx", "fovea", "fit", "publish", "seeded")
LEVEL_BYTES = {Level.OK: DiagnosticStatus.OK, Level.WARN: DiagnosticStatus.WARN,
               Level.ERROR: DiagnosticStatus.ERROR, Level.STALE: DiagnosticStatus.STALE}



@dataclass
class _Frame:
    """One image on its way through the workers."""

    msg: Image
    arrival: float  # time.monotonic() at the image callback
    rgb: np.ndarray
    stamp: float  # header.stamp (s)
    comparable: bool  # a usable stamp: compared with the encoders
    decode_s: float
    wait_s: float  # from the image's arrival to the first worker taking it
    pipelined: bool = False  # its fovea and fit go to the second worker
    first: object = None  # pipelined: the estimator's first stage


def default_file(*parts: str) -> tuple[str, str]:
    """(path, note): the installed share folder's file, else the source tree's; when neither exists,
    the share folder's path and a note naming the places searched."""
    p = data_file(*parts)
    if p.exists():
        return str(p), ""
    roots = [share_dir()] + ([SOURCE_ROOT] if (SOURCE_ROOT / "package.xml").is_file() else [])  # a checkout
    searched = list(dict.fromkeys(str(r.joinpath(*parts)) for r in roots))
    return searched[0], " (searched " + ", ".join(searched) + ")"


def stamp_to_sec(stamp) -> float:
    return stamp.sec + stamp.nanosec * 1e-9


def step_event_text(ev) -> str:
    if ev is None:
        return "none"
    t, level, jump, size = ev
    return (f"{level.name} at image stamp {t:.3f} s: encoder jumped {math.degrees(jump):+.1f} deg, discrepancy changed "
            f"{math.degrees(size):.1f} deg")


def confidence_tolerance_deg(estimator) -> float:
    """The angle (deg) the estimator's confidence refers to (P(|error| < it)): its fitter's, else the default."""
    tol = getattr(getattr(estimator, "fitter", None), "angle_tolerance", DEFAULT_ANGLE_TOLERANCE)
    return float(np.degrees(np.max(tol)))


class EstimatorNode(Node):
    """The estimator node.  ``estimator`` (optional): any object with ``estimate(image_rgb, stamp)``
    returning an :class:`~armpose_ros.estimator.Estimate`, and ``robot``, ``camera``,
    ``joint_names``, ``model_name``; default: :meth:`Estimator.load` of the ``model_path`` parameter.
    ``frame_hook(record: dict)`` is called after every processed frame (benchmarks, tests)."""

    def __init__(self, estimator=None, *, node_name: str = NODE_NAME, frame_hook=None, **kwargs):
        super().__init__(node_name, **kwargs)
        self._lock = threading.RLock()
        self._wake = threading.Condition(self._lock)
        self._encoder_arrived = threading.Condition(self._lock)
        self._frame_hook = frame_hook
        self.inputs = InputLog()  # every kind of bad input: its newest reason and a count (armpose_ros.inputs)
        self._last_log: dict[str, float] = {}
        self._pending = None  # the newest image not taken yet: (msg, arrival)
        self._pending_second = None  # pipelined: the newest first stage not finished yet
        self._second_busy = False  # the second worker is finishing a frame
        self._warming = False  # the first worker is warming the estimator up (before its first frame)
        self._pipelining = False  # the first worker's choice for the image it took last
        self._wake_second = threading.Condition(self._lock)
        self._running = True
        self._dirty = False  # something that may change a level happened since the last check
        self.counts = {"processed": 0, "dropped": 0, "lost": 0, "images_rejected": 0, "not_compared": 0,
                       "failed": 0}
        self._image_rate, self._joint_rate, self._proc_rate = RateMeter(), RateMeter(), RateMeter()
        self._stage = {s: Window() for s in STAGES}
        self._latency = Window()
        self._last_image_arrival: float | None = None
        self._last_usable_image_arrival: float | None = None  # of the last image that could be decoded
        self._last_image_stamp: float | None = None
        self._last_processed_stamp: float | None = None
        self._last_published_state = None
        self._last_diag_time = -math.inf
        self._last_debug = -math.inf  # the last ~/debug_image drawn (time.monotonic())
        self.setup_error = ""
        self.estimator = None
        # a list: every monitor update's inputs are appended (stamp, estimate, confidence, encoder, jumps, seeded);
        # offline.bags.remonitor runs the monitor again on them, in seconds instead of a replay
        self.monitor_inputs: list | None = None
        self.confidence_tolerance_deg = None
        self.monitor: FaultMonitor | None = None
        self.buffer: EncoderBuffer | None = None
        self.camera: CameraModel | None = None

        p = self._declare_all()
        self.params = p
        self.inputs.hold_s = float(p["input_problem_hold_s"])
        self.joint_names = list(p["joint_names"])
        self.model_path = ""
        self.model_name = ""
        self._setup(p, estimator)
        # two stages in two threads: the parameter, and an estimator that splits into stages (test doubles may not)
        splits = all(callable(getattr(self.estimator, f, None)) for f in ("first_stage", "second_stage"))
        self.scheduler = Scheduler(self._scheduling_mode(p) if splits else "sequential")

        rel = ReliabilityPolicy.BEST_EFFORT if str(p["image_reliability"]).lower() == "best_effort" \
            else ReliabilityPolicy.RELIABLE
        if str(p["image_reliability"]).lower() not in ("reliable", "best_effort"):
            self._problem("parameters", f"image_reliability '{p['image_reliability']}' is not reliable or "
                                        "best_effort; using reliable", "invalid")
        image_qos = QoSProfile(depth=1, history=HistoryPolicy.KEEP_LAST, reliability=rel)
        self._image_sub = self.create_subscription(
            Image, "image", self._on_image, image_qos,
            event_callbacks=SubscriptionEventCallbacks(incompatible_qos=self._on_image_qos_incompatible,
                                                       message_lost=self._on_images_lost))
        self._joint_sub = self.create_subscription(
            JointState, "joint_states", self._on_joint_states, 100,
            event_callbacks=SubscriptionEventCallbacks(incompatible_qos=self._on_joint_qos_incompatible))
        self._joint_pub = self.create_publisher(JointState, "~/joint_states", 10)
        self._diag_pub = self.create_publisher(DiagnosticArray, "/diagnostics", 10)
        self._debug_pub = self.create_publisher(Image, "~/debug_image", 1) if p["publish_debug_image"] else None
        self._points_pub = self.create_publisher(PointCloud2, "~/points", 1) if p["publish_points"] else None
        period = float(p["diagnostics_period_s"])
        if not period > 0:
            self._problem("parameters", f"diagnostics_period_s must be > 0, got {period}; using 1.0", "invalid")
            period = 1.0
        self._diag_period = period
        self._timer = self.create_timer(min(0.1, period), self._on_timer)
        self._workers = [threading.Thread(target=self._work, name="armpose_estimator_worker", daemon=True)]
        if self.scheduler.mode != "sequential":
            self._workers.append(threading.Thread(target=self._work_second, name="armpose_estimator_second",
                                                  daemon=True))
        for w in self._workers:
            w.start()
        if self.setup_error:
            self.get_logger().error(f"not estimating: {self.setup_error}")
        else:
            self.get_logger().info(f"estimating with model '{self.model_name}' ({self.model_path or 'injected'}); "
                                   f"images on {self._image_sub.topic_name}, encoders on "
                                   f"{self._joint_sub.topic_name}")

    # --- parameters and setup -----------------------------------------------------------
    def _declare_all(self) -> dict:
        out = {}
        for name, p in PARAMETERS.items():
            out[name] = self._declare(name, p.default, p.description)
        # a params file or override naming a parameter this node does not have (a typo, or one renamed such as
        # 'pipelined' -> 'scheduling') would be ignored without a word; rclpy keeps them in _parameter_overrides
        given = set(getattr(self, "_parameter_overrides", {})) - set(getattr(self, "_parameters", {}))
        unknown = sorted(n for n in given if not n.startswith("qos_overrides."))
        if unknown:
            self._problem("parameters", f"unknown parameter{'s' if len(unknown) > 1 else ''} {', '.join(unknown)} "
                                        "ignored: this node does not declare it (ros2 param list shows those it does)",
                          "unknown")
        return out

    def _declare(self, name, default, description):
        try:
            return self.declare_parameter(
                name, default, ParameterDescriptor(description=description, read_only=True)).value
        except InvalidParameterTypeException:
            pass
        # the params file gave another type (e.g. 1 for 1.0): accept what can be converted
        value = self.declare_parameter(
            name, default, ParameterDescriptor(description=description, read_only=True, dynamic_typing=True)).value
        try:
            if isinstance(default, bool):
                if not isinstance(value, bool):
                    raise TypeError
                return value
            if isinstance(default, float | int):
                return type(default)(value)
            if isinstance(default, list):
                return [type(default[0])(v) for v in value]
            return str(value)
        except (TypeError, ValueError):
            self._problem("parameters", f"parameter {name}={value!r} has the wrong type "
                                        f"(expected {type(default).__name__}); using {default!r}")
            return default

    def _scheduling_mode(self, p: dict) -> str:
        mode = str(p["scheduling"]).lower()
        if mode not in SCHEDULING_MODES:
            self._problem("parameters", f"scheduling '{p['scheduling']}' is not one of {', '.join(SCHEDULING_MODES)}; "
                                        "using auto", "invalid")
            return "auto"
        return mode

    def _setup(self, p: dict, estimator) -> None:
        """Camera, model, monitor and encoder buffer; on failure the node runs and reports ERROR."""
        try:
            cam_path, note = (p["camera_config"], "") if p["camera_config"] else default_file(*DEFAULT_CAMERA)
            try:
                self.camera = CameraModel.from_yaml(cam_path)
            except (OSError, ValueError, TypeError, KeyError, AttributeError) as e:
                raise RuntimeError(f"camera config unreadable: {e}{note}") from e
            if estimator is None:
                self.model_path, note = (p["model_path"], "") if p["model_path"] else default_file(*DEFAULT_MODEL)
                try:
                    estimator = Estimator.load(self.model_path, threads=int(p["onnx_threads"]),
                                               # pipelined, the fovea already runs beside the next first stage
                                               overlap_fovea=bool(p["overlap_fovea"])
                                               and str(p["scheduling"]).lower() != "pipelined",
                                               fit_mode=str(p["fit_mode"]), joint_names=self.joint_names,
                                               robot_name=str(p["robot_name"]), camera=self.camera)
                except ModelError as e:
                    raise RuntimeError(f"{e}{note}") from e
            self.model_name = str(getattr(estimator, "model_name", type(estimator).__name__))
            names = list(getattr(estimator, "joint_names", self.joint_names))
            if names != self.joint_names:
                raise RuntimeError(f"the estimator's joints {names} differ from the joint_names parameter "
                                   f"{self.joint_names}")
            self.confidence_tolerance_deg = confidence_tolerance_deg(estimator)
            cfg = MonitorConfig.from_params(p, self.confidence_tolerance_deg)
            robot = getattr(estimator, "robot", None)
            # poses a single image is read as either way (the wrist's flip, the shoulder's near-twin): compare the
            # encoder with the nearest one
            twins = getattr(robot, "image_twins", None)
            self.monitor = FaultMonitor(cfg, equivalent=twins)
            self.buffer = EncoderBuffer(self.joint_names, list(p["encoder_joint_names"]),
                                        float(p["sync_tolerance_s"]), float(p["encoder_history_s"]),
                                        stale_after_s=float(p["encoder_timeout_s"]))
            self.estimator = estimator
        except (RuntimeError, ValueError, TypeError) as e:
            self.setup_error = str(e)
            self.estimator = None

    @property
    def ready(self) -> bool:
        return self.estimator is not None and not self.setup_error

    # --- problems (input faults that must be reported, never raised) ----------------------
    def _problem(self, kind: str, message: str, reason: str | None = None) -> None:
        """Record an input problem on ``kind`` (a topic, or 'parameters', 'estimate', ...) of ``reason`` (a tag of
        armpose_ros.inputs.REJECTIONS; a :class:`~armpose_ros.sync.Reason` message carries its own)."""
        reason = reason or getattr(message, "reason", None) or "other"
        message = str(message)
        now = time.monotonic()
        with self._lock:
            self.inputs.add(kind, reason, message, now)
            self._dirty = True
        if now - self._last_log.get((kind, reason), -math.inf) > 5.0:
            self._last_log[(kind, reason)] = now
            self.get_logger().warning(f"{kind}: {message}")

    # --- callbacks ----------------------------------------------------------------------
    def _on_image(self, msg: Image) -> None:
        now = time.monotonic()
        with self._wake:
            self._image_rate.tick(now)
            self._last_image_arrival = now
            dropped = self._pending is not None
            if dropped:
                self.counts["dropped"] += 1
            self.scheduler.on_image(dropped)
            self._pending = (msg, now)
            self._wake.notify()

    def _on_image_qos_incompatible(self, event) -> None:
        policy = qos_policy_name_from_kind(event.last_policy_kind)
        self._problem("image_qos", f"an image publisher has an incompatible QoS ({policy}); with a best-effort "
                                   "camera set image_reliability: best_effort", "incompatible_qos")

    def _on_joint_qos_incompatible(self, event) -> None:
        policy = qos_policy_name_from_kind(event.last_policy_kind)
        self._problem("joint_states_qos", f"a joint_states publisher has an incompatible QoS ({policy})",
                      "incompatible_qos")

    def _on_images_lost(self, event) -> None:
        with self._lock:
            self.counts["lost"] += int(event.total_count_change)

    def _on_joint_states(self, msg: JointState) -> None:
        now = time.monotonic()
        with self._lock:
            self._joint_rate.tick(now)
            if self.buffer is None:
                return
            problems = self.buffer.add(stamp_to_sec(msg.header.stamp), msg.name, msg.position, arrival=now)
            self._encoder_arrived.notify_all()
        for p in problems:
            self._problem("joint_states", p)

    def _work(self) -> None:
        """The first worker: decode and estimate the newest image (pipelined: its first stage only, handed to the
        second worker, which may still be finishing the frame before).  Pipelined, it takes an image only once
        the second worker has taken the last first stage: a first stage is never computed to wait or be dropped,
        and the image it reads is the newest when the second worker can soon take it."""
        self._warm_up()
        while (item := self._take(self._wake, "_pending", self._first_worker_free)) is not None:
            self._guarded(self._process, *item, self._pipelining)

    def _warm_up(self) -> None:
        """Before the first frame: the estimator's warm-up (compiling the fit on the first start after an install,
        under a minute; loading it from the cache after), reported on the pipeline status while it runs.  Images that
        arrive meanwhile wait in the one-image slot, as when busy."""
        warm = getattr(self.estimator, "warm_up", None) if self.ready else None
        if not callable(warm):
            return
        with self._lock:
            self._warming = True
            self._dirty = True
        try:
            seconds = warm()
            self.get_logger().info(f"pose fit ready ({seconds:.1f} s to compile or load)")
        except Exception as e:  # the first frame will show what is wrong; the warm-up only saves it time
            self._problem("processing", f"warm-up failed: {type(e).__name__}: {e}", "failed")
        finally:
            with self._lock:
                self._warming = False
                self._dirty = True

    def _first_worker_free(self) -> bool:
        """(Lock held.) Whether the first worker may take the newest image, choosing how it runs: pipelined once
        the second worker has taken the last first stage; one frame at a time once the second worker is idle
        too, so that frames are finished in order when the scheduler switches back."""
        if self._pending_second is not None:
            return False
        self._pipelining = self.scheduler.choose(time.monotonic())
        return self._pipelining or not self._second_busy

    def _work_second(self) -> None:
        """Pipelined: the second worker finishes the newest first stage (fovea, fit, compare, publish)."""
        while (frame := self._take(self._wake_second, "_pending_second", busy="_second_busy")) is not None:
            with self._wake:
                self._wake.notify()  # the first worker may take the next image
            self._guarded(self._finish, frame)
            with self._wake:
                self._second_busy = False
                self._wake.notify()  # one frame at a time waits for this

    def _take(self, cond: threading.Condition, slot: str, free=lambda: True, busy: str | None = None):
        """Wait for the one-item ``slot`` (and ``free()``) and empty it, setting the flag ``busy`` in the same
        step; None once the node stops."""
        with cond:
            while self._running and (getattr(self, slot) is None or not free()):
                cond.wait(0.5)
            if not self._running:
                return None
            item = getattr(self, slot)
            setattr(self, slot, None)
            if busy is not None:
                setattr(self, busy, True)
            return item

    def _guarded(self, fn, *args) -> None:
        try:
            fn(*args)
        except Exception as e:  # never let one frame kill a worker
            self._count("failed")
            self._problem("processing", f"frame failed: {type(e).__name__}: {e}", "failed")
            self.get_logger().debug(traceback.format_exc())

    def _count(self, what: str) -> None:
        with self._lock:  # two workers when pipelined
            self.counts[what] += 1

    # --- one frame ----------------------------------------------------------------------
    def _process(self, msg: Image, arrival: float, pipelined: bool = False) -> None:
        if not self.ready:
            self._count("images_rejected")
            return
        t0 = time.perf_counter()
        waited = time.monotonic() - arrival
        try:
            rgb = decode_msg(msg, expected_size=(self.camera.width, self.camera.height))
        except ImageDecodeError as e:
            self._count("images_rejected")
            self._problem("image", f"image rejected: {e}", e.reason)
            return
        t_decode = time.perf_counter() - t0
        with self._lock:
            self._last_usable_image_arrival = arrival
        stamp = stamp_to_sec(msg.header.stamp)
        comparable = True
        if stamp == 0.0:
            comparable = False
            self._count("not_compared")
            self._problem("image", "image header.stamp is zero (not set by the camera driver): estimated, "
                                   "not compared with the encoders", "zero_stamp")
        elif self._last_processed_stamp is not None and stamp < self._last_processed_stamp:
            self._problem("image", f"image stamp went backwards by {self._last_processed_stamp - stamp:.3f} s "
                                   "(clock reset or replay?): fault timers restarted", "stamp_backwards")
        frame = _Frame(msg, arrival, rgb, stamp, comparable, t_decode, waited, pipelined)
        if not pipelined:
            self._finish(frame)
            return
        try:
            frame.first = self.estimator.first_stage(rgb)
        except ValueError as e:
            self._count("failed")
            self._problem("estimate", f"estimation failed: {e}", "failed")
            return
        with self._wake_second:
            if self._pending_second is not None:  # not while _work waits for the slot to empty; kept as a guard
                self.counts["dropped"] += 1
            self._pending_second = frame
            self._wake_second.notify()

    def _finish(self, frame: _Frame) -> None:
        """The rest of a frame: (the second stage of) the estimate, publishing, the comparison with the encoders."""
        msg, arrival, rgb, stamp, comparable = frame.msg, frame.arrival, frame.rgb, frame.stamp, frame.comparable
        try:
            est = self.estimator.estimate(rgb, stamp=stamp) if frame.first is None \
                else self.estimator.second_stage(frame.first, stamp)
        except ValueError as e:
            self._count("failed")
            self._problem("estimate", f"estimation failed: {e}", "failed")
            return
        # the estimate does not depend on the encoders: publish it first
        t1 = time.perf_counter()
        self._publish_estimate(msg, est)
        published = time.monotonic()
        if self._points_pub is not None and self._points_pub.get_subscription_count() > 0:
            self._publish_points(msg, est)
        t_pub = time.perf_counter() - t1
        enc, jumps = None, None
        with self._lock:
            if comparable:
                self._wait_for_encoder(stamp)
                look = self.buffer.lookup(stamp)
                if look.any:
                    enc = look.positions
                else:
                    self.counts["not_compared"] += 1
                    if not self.buffer.is_stale(time.monotonic()):  # stale is reported as STALE
                        self._problem("sync", f"image not compared: {look.reason}", "no_encoder_at_image")
                if look.any and not look.all:
                    self._problem("sync", f"some joints not compared: {look.reason}", "some_joints")
                # the encoder's jumps since the last frame, on its full-rate stream (the step check)
                prev = self._last_processed_stamp
                jumps = self.buffer.jumps(prev if prev is not None and prev < stamp else None, stamp)
        # the image's verdict on the encoder: the same cloud fitted from the encoder's pose (outside the lock)
        t_s = time.perf_counter()
        seeded = self._seeded(est, enc)
        t_seeded = time.perf_counter() - t_s
        with self._lock:
            if comparable:
                # a level change, or a step alarm's new evidence (e.g. the camera now confirms an encoder jump),
                # is published at once
                before = [(r.level, r.step_event) for r in self.monitor.reports()]
                self.monitor.update(stamp, np.asarray(est.q, dtype=float), est.confidence, enc, jumps,
                                    seeded=None if seeded is None else seeded.discrepancy)
                if self.monitor_inputs is not None:  # a harness re-scores the monitor offline from these
                    self.monitor_inputs.append((stamp, est.q, est.confidence, enc, jumps,
                                                None if seeded is None else seeded.discrepancy,
                                                None if seeded is None else seeded.sigma,
                                                (getattr(est, "cost", np.nan),
                                                 np.nan if seeded is None else seeded.cost),
                                                self._twin_costs(est)))
                self._dirty |= [(r.level, r.step_event) for r in self.monitor.reports()] != before
                self._last_processed_stamp = stamp
        if self._debug_pub is not None and self._debug_pub.get_subscription_count() > 0 and self._debug_due():
            t2 = time.perf_counter()
            self._publish_debug(msg, rgb, est, enc)
            t_pub += time.perf_counter() - t2
        done = time.monotonic()
        timings = {"wait": frame.wait_s, "decode": frame.decode_s, **est.timings, "seeded": t_seeded, "publish": t_pub}
        with self._lock:
            self.counts["processed"] += 1
            self._proc_rate.tick(done)
            self._latency.add(published - arrival)
            for k, w in self._stage.items():
                if k in timings:
                    w.add(timings[k])
            self._last_image_stamp = stamp
        if self._frame_hook is not None:
            self._frame_hook({"stamp": stamp, "arrival": arrival, "published": published, "done": done,
                              "latency": published - arrival, "timings": timings, "dropped": self.counts["dropped"],
                              "compared": enc is not None, "pipelined": frame.pipelined,
                              "fovea_overlapped": bool(getattr(est, "fovea_overlapped", False))})
        if self._dirty:  # a level may have changed: publish at once (the timer covers the rest)
            self._dirty = False
            self._maybe_publish_diagnostics()

    def _seeded(self, est, enc):
        """The estimator's seeded fit at the encoder's pose (None without an encoder value, or for an estimator
        without one, e.g. a test double); a failure is an input problem, not a crash."""
        fn = getattr(self.estimator, "seeded", None)
        if enc is None or not callable(fn):
            return None
        try:
            return fn(est, enc)
        except ValueError as e:
            self._problem("estimate", f"seeded fit failed: {e}", "failed")
            return None

    def _twin_costs(self, est):
        """The blind estimate's image twins' costs on its cloud (recorded for offline work on the twin choice)."""
        fn = getattr(self.estimator, "twin_costs", None)
        try:
            return fn(est) if callable(fn) else None
        except ValueError:
            return None

    def _wait_for_encoder(self, stamp: float) -> None:
        """Wait (lock held) up to sync_wait_s for a sample at or after ``stamp``, so that the encoder
        positions are interpolated rather than held, when a usable but older sample is all there is."""
        deadline = time.monotonic() + float(self.params["sync_wait_s"])
        tol = self.buffer.tolerance_s
        while self._running:
            newest = self.buffer.newest_stamp
            left = deadline - time.monotonic()
            if newest is None or newest >= stamp or newest < stamp - tol or left <= 0:
                return
            self._encoder_arrived.wait(left)

    def _publish_estimate(self, img: Image, est) -> None:
        js = JointState()
        js.header.stamp = img.header.stamp
        js.name = list(self.joint_names)
        js.position = [float(v) for v in wrap_angle(np.asarray(est.q, dtype=float))]  # [-pi, pi): one pose, one value
        self._joint_pub.publish(js)

    def _publish_points(self, img: Image, est) -> None:
        P = np.asarray(est.points, dtype=np.float32).reshape(-1, 3)
        kept = np.asarray(est.kept, dtype=np.float32).reshape(-1, 1)
        data = np.concatenate([P, kept], axis=1).astype(np.float32)
        pc = PointCloud2()
        pc.header.stamp = img.header.stamp
        pc.header.frame_id = str(self.params["base_frame"])
        pc.height, pc.width = 1, len(P)
        pc.fields = [PointField(name=n, offset=4 * i, datatype=PointField.FLOAT32, count=1)
                     for i, n in enumerate(("x", "y", "z", "kept"))]
        pc.is_bigendian = False
        pc.point_step, pc.row_step = 16, 16 * len(P)
        pc.is_dense = bool(np.isfinite(P).all())
        pc.data = byte_array(data)
        self._points_pub.publish(pc)

    def _debug_due(self) -> bool:
        """Whether ~/debug_image is to be drawn for this frame (at most debug_image_max_hz)."""
        hz = float(self.params["debug_image_max_hz"])
        now = time.monotonic()
        with self._lock:  # two workers when pipelined
            if hz > 0 and now - self._last_debug < 1.0 / hz:
                return False
            self._last_debug = now
        return True

    def _publish_debug(self, img: Image, rgb, est, enc) -> None:
        from ..overlay import draw_overlay

        with self._lock:
            reports = self.monitor.reports()
        out = draw_overlay(rgb, self.estimator.robot, self.camera, est.q, enc, reports, est.points, est.kept,
                           status_text=f"{self.model_name}  dropped {self.counts['dropped']}",
                           stamp=stamp_to_sec(img.header.stamp))
        m = Image()
        m.header = img.header
        m.height, m.width = out.shape[:2]
        m.encoding, m.is_bigendian, m.step = "rgb8", 0, out.shape[1] * 3
        m.data = byte_array(out)
        self._debug_pub.publish(m)

    # --- diagnostics ----------------------------------------------------------------------
    def _on_timer(self) -> None:
        self._maybe_publish_diagnostics()

    def _maybe_publish_diagnostics(self) -> None:
        """Publish /diagnostics when a level or a step alarm's evidence changed, or the period is over (in order:
        under the lock)."""
        now = time.monotonic()
        with self._lock:
            if not self._running:  # destroy_node ran (or waits for this callback): the handles are going away
                return
            statuses = self.build_statuses(now)
            levels = (tuple(s.level for s in statuses),
                      tuple(r.step_event for r in self.monitor.reports()) if self.monitor is not None else ())
            if levels == self._last_published_state and now - self._last_diag_time < self._diag_period:
                return
            self._last_published_state = levels
            self._last_diag_time = now
            arr = DiagnosticArray()
            arr.header.stamp = self.get_clock().now().to_msg()
            arr.status = statuses
            self._diag_pub.publish(arr)

    def _status(self, name: str, level: Level, message: str, values: list[tuple[str, str]]) -> DiagnosticStatus:
        s = DiagnosticStatus()
        s.level = LEVEL_BYTES[level]
        s.name = f"{self.get_name()}: {name}"
        s.message = message
        s.hardware_id = str(self.params["hardware_id"])
        s.values = [KeyValue(key=k, value=v) for k, v in values]
        return s

    def build_statuses(self, now: float) -> list[DiagnosticStatus]:
        """The current statuses: one per joint, then the pipeline (call with the lock held)."""
        image_age = None if self._last_image_arrival is None else now - self._last_image_arrival
        usable_age = None if self._last_usable_image_arrival is None else now - self._last_usable_image_arrival
        enc_age = self.buffer.age(now) if self.buffer is not None else math.inf
        enc_stale = self.buffer is None or self.buffer.is_stale(now)
        ages = dict(now=now, log=self.inputs, setup_error="" if self.ready else (self.setup_error or "no estimator"),
                    image_age=image_age, usable_image_age=usable_age,
                    image_timeout_s=float(self.params["image_timeout_s"]), enc_age=enc_age, enc_stale=enc_stale)
        stale_msg = joint_stale(**ages)
        # --- joints
        joint_statuses = []
        reports = self.monitor.reports() if self.monitor is not None else \
            [JointReport(n, Level.STALE, "") for n in self.joint_names]
        nan = np.full(len(self.joint_names), np.nan)
        cov_w, cov_e = self.monitor.coverage() if self.monitor is not None else (nan, nan)
        window = f"{self.monitor.config.coverage_window_s if self.monitor is not None else COVERAGE_WINDOW_S:g}"
        for j, (name, r) in enumerate(zip(self.joint_names, reports, strict=True)):
            check, raised_by, held = Check.STALE, RaisedBy.NONE, False
            if stale_msg is not None:
                level, msg = Level.STALE, stale_msg
            else:
                level, msg, check, raised_by, held = r.level, r.message, r.check, r.raised_by, r.held
            values = [("encoder (deg)", _deg(r.encoder)), ("estimate (deg)", _deg(r.estimate)),
                      ("discrepancy (deg)", _deg(r.discrepancy)), ("warn threshold (deg)", _deg(r.warn)),
                      ("error threshold (deg)", _deg(r.error)), ("confidence", _num(r.confidence, 3)),
                      ("min confidence", _num(self.monitor.config.min_confidence if self.monitor else math.nan, 3)),
                      ("checked", "true" if r.checked else "false"),
                      ("check", check.value), ("raised by", raised_by.value), ("held", "true" if held else "false"),
                      ("discrepancy change (deg)", _deg(r.step)),
                      ("step warn threshold (deg)", _deg(self.monitor.step_warn[j] if self.monitor else math.nan)),
                      ("step error threshold (deg)", _deg(self.monitor.step_error[j] if self.monitor else math.nan)),
                      ("last step alarm", step_event_text(r.step_event)),
                      ("seeded discrepancy (deg)", _deg(r.seeded)), ("evidence (deg)", _deg(r.evidence)),
                      ("evidence window (s)", _num(r.evidence_window, 1)),
                      ("evidence short warn threshold (deg)", _deg(self.monitor.evidence_warn[j, 0]
                                                                   if self.monitor else math.nan)),
                      ("evidence long warn threshold (deg)", _deg(self.monitor.evidence_warn[j, 1]
                                                                  if self.monitor else math.nan)),
                      (f"checked at WARN, last {window} s (%)", _num(100 * cov_w[j], 1)),
                      (f"checked at ERROR, last {window} s (%)", _num(100 * cov_e[j], 1)),
                      ("image stamp (s)", _num(self._last_image_stamp, 6))]
            joint_statuses.append(self._status(name, level, msg, values))
        # --- pipeline
        state, level, msg = pipeline_state(**ages, warming=self._warming, image_topic=self._image_sub.topic_name,
                                           joint_topic=self._joint_sub.topic_name, processed=self.counts["processed"],
                                           rate_hz=self._proc_rate.rate(now), image_rate_hz=self._image_rate.rate(now))
        values = [("state", state.value), ("model", self.model_name or "none"),
                  ("model path", self.model_path or "injected"),
                  ("image topic", self._image_sub.topic_name), ("joint_states topic", self._joint_sub.topic_name),
                  ("image rate (Hz)", _num(self._image_rate.rate(now), 2)),
                  ("joint_states rate (Hz)", _num(self._joint_rate.rate(now), 2)),
                  ("processing rate (Hz)", _num(self._proc_rate.rate(now), 2)),
                  ("latency p50 (ms)", _num(self._latency.percentile(50) * 1e3, 2)),
                  ("latency p99 (ms)", _num(self._latency.percentile(99) * 1e3, 2)),
                  ("latency last (ms)", _num(self._latency.last * 1e3, 2)),
                  ("scheduling", self.scheduler.describe())]
        values += [(f"{s} p50 (ms)", _num(w.percentile(50) * 1e3, 2)) for s, w in self._stage.items()]
        values += [("frames processed", str(self.counts["processed"])),
                   ("frames dropped (busy)", str(self.counts["dropped"])),
                   ("frames lost in transport", str(self.counts["lost"])),
                   ("images rejected", str(self.counts["images_rejected"])),
                   ("frames failed", str(self.counts["failed"])),
                   ("frames not compared", str(self.counts["not_compared"])),
                   ("joint_states rejected", str(self.buffer.rejected if self.buffer else 0)),
                   ("last image stamp (s)", _num(self._last_image_stamp, 6))]
        values += self.inputs.key_values(now)
        return joint_statuses + [self._status("pipeline", level, msg, values)]

    # --- shutdown ---------------------------------------------------------------------------
    def destroy_node(self):
        """Stop the worker and the timer first: an executor in another thread may still be running one of our
        callbacks (it finishes under the lock, later ones see ``_running`` false and return)."""
        with self._wake:
            self._running = False
            self._wake.notify_all()
            self._wake_second.notify_all()
        self._timer.cancel()
        for w in self._workers:
            if w.is_alive() and threading.current_thread() is not w:
                w.join(timeout=5.0)
        close = getattr(self.estimator, "close", None)  # the fovea's worker thread (overlap_fovea)
        if callable(close):
            close()
        return super().destroy_node()


def _deg(v) -> str:
    return "nan" if v is None or not np.isfinite(v) else f"{math.degrees(float(v)):.3f}"


def _num(v, digits: int) -> str:
    return "nan" if v is None or not np.isfinite(v) else f"{float(v):.{digits}f}"


def spin(make_node, args=None) -> None:
    """Init rclpy (unless the caller did), build the node with ``make_node()``, spin until Ctrl-C or
    shutdown, clean up."""
    if not rclpy.ok():
        use_package_dds_profile()  # images through shared memory, not fragmented UDP (config/fastdds.xml)
        rclpy.init(args=args)
    node = None
    # the executor first: a SIGINT while it is being constructed leaves a half-built object whose
    # __del__ prints a traceback; once the node has logged that it runs, the executor exists
    executor = SingleThreadedExecutor()
    try:
        node = make_node()
        executor.add_node(node)
        executor.spin()
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except RuntimeError:  # rclpy's RCLError: a SIGINT shut the context down while the executor built its wait set
        if rclpy.ok():
            raise
    finally:
        if node is not None:
            node.destroy_node()
        rclpy.try_shutdown()


def main(args=None) -> None:
    spin(EstimatorNode, args)


if __name__ == "__main__":
    main()
