"""The estimator node's parameters, defined once: name, default and description.

The node declares exactly these (read-only, with their descriptions), ``config/estimator.yaml`` holds the
same defaults (a test compares them), and every offline tool that needs a node setting (the replay
harness, the monitor's tuning, the benchmarks) reads them here instead of from the node module.  The
fault monitor's settings are built from them by :meth:`armpose_ros.monitor.MonitorConfig.from_params`,
whose own defaults are these.  No ROS import: offline tools and tests read it without rclpy.
"""
from __future__ import annotations

import copy
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

JOINTS = ("joint_a1", "joint_a2", "joint_a3", "joint_a4", "joint_a5", "joint_a6")
NODE_NAME = "armpose_estimator"


@dataclass(frozen=True)
class Param:
    """One parameter: its default (which also fixes its type) and the description ``ros2 param describe`` shows."""

    default: object
    description: str


class ParameterError(ValueError):
    """A parameter set names a parameter the node does not have."""


def _p(default, description: str) -> Param:
    return Param(list(default) if isinstance(default, tuple) else default, description)


# read once at start-up (read-only)
PARAMETERS: dict[str, Param] = {k: _p(*v) for k, v in {
    "model_path": ("", "ONNX model of the perspective generator (its .json metadata beside it); empty: "
                       "models/kr6r900sixx.onnx in the installed share folder, else the source tree"),
    "camera_config": ("", "camera_calibration YAML with an extrinsics block; empty: config/camera.yaml "
                          "(share folder, else source tree). Must match the camera the model was trained for"),
    "robot_name": ("kuka_kr6r900sixx", "robot name the model metadata must carry (empty: do not check)"),
    "joint_names": (list(JOINTS), "the robot's joints in the model's order; the names published on ~/joint_states"),
    "encoder_joint_names": (list(JOINTS), "names of the same joints (same order) in the incoming joint_states"),
    "base_frame": ("base_link", "frame_id of ~/points (the robot base frame)"),
    "hardware_id": ("kuka_kr6r900sixx", "hardware_id of the diagnostic statuses"),
    "sync_tolerance_s": (0.05, "encoder samples at most this far (s) from an image stamp are used; images "
                               "without any are estimated but not compared"),
    "sync_wait_s": (0.02, "when no encoder sample newer than an image stamp has arrived yet, wait this long (s) "
                          "for one before using the newest sample"),
    "encoder_history_s": (2.0, "seconds of joint states kept for pairing with image stamps"),
    "warn_threshold_deg": ([19.0, 30.0, 160.0, 179.0, 130.0, 100.0],
                           "per-joint WARN threshold of |estimate - encoder| (deg)"),
    "error_threshold_deg": ([28.0, 40.0, 180.0, 180.0, 180.0, 175.0],
                            "per-joint ERROR threshold of |estimate - encoder| (deg)"),
    "step_warn_threshold_deg": ([3.0, 3.0, 3.0, 5.0, 5.0, 180.0],
                                "step check, per joint: WARN when the encoder jumps and the signed discrepancy changes "
                                "by this much (deg; 180: off)"),
    "step_error_threshold_deg": ([8.0, 8.0, 8.0, 180.0, 180.0, 180.0],
                                 "step check, per joint: ERROR when the discrepancy changes by this much (deg; 180: "
                                 "WARN only)"),
    "step_window_s": (0.5, "step check: the median discrepancy of this recent window (s) ..."),
    "step_baseline_s": (2.0, "... is compared with its median over this long (s) before it"),
    "step_persistence_s": (0.3, "step check: the change must exceed its threshold this long (s)"),
    "step_hold_s": (5.0, "step check: an alarm whose encoder does not jump back clears after this long (s; about "
                         "half the evidence check's short window, which holds a lasting offset from there); the "
                         "event stays in the joint status's 'last step alarm'"),
    "step_encoder_fraction": (0.5, "step check: the encoder itself must jump by this fraction of the threshold "
                                   "between two joint_states samples (beyond its constant-velocity prediction); a "
                                   "jump of the camera's reading alone is not an encoder fault"),
    "step_jump_warn": (True, "step check: an encoder jump of the step WARN threshold between two joint_states "
                             "samples (10 ms at 100 Hz; beyond its constant-velocity prediction) raises WARN at once, "
                             "whatever the camera says (no arm moves like that); the camera may make it an ERROR"),
    "step_min_confidence": (0.0, "step check: frames whose joint confidence is below this are left out"),
    "evidence_short_s": (10.0, "evidence check: the short window (s) over which the median of the encoder-seeded "
                               "fit's discrepancy is compared with evidence_short_warn_deg (large faults, in "
                               "seconds)"),
    "evidence_long_s": (60.0, "evidence check: the long window (s), compared with evidence_long_warn_deg (small "
                              "lasting offsets and drifts, while the arm passes through several poses)"),
    "evidence_short_warn_deg": ([7.0, 5.0, 12.5, 45.0, 56.0, 37.5],
                                "evidence check, per joint: WARN when the short window's median seeded discrepancy "
                                "reaches this (deg; 180: off; benchmarks/offset_recovery.py chose these)"),
    "evidence_long_warn_deg": ([4.0, 3.5, 5.5, 24.0, 9.5, 12.5],
                               "evidence check, per joint: WARN when the long window's median seeded discrepancy "
                               "reaches this (deg; 180: off)"),
    "evidence_error_factor": (2.0, "evidence check: ERROR at this multiple of a window's WARN threshold"),
    "evidence_min_fill": (0.8, "evidence check: a window is judged once this fraction of it has passed"),
    "persistence_s": (0.5, "a threshold must be exceeded this long (image-stamp time) before the level is raised"),
    "clear_fraction": (0.7, "hysteresis: a level clears when the discrepancy is below this fraction of its "
                            "threshold ..."),
    "clear_time_s": (1.0, "... for this long (s)"),
    "min_confidence": (0.99, "a threshold is checked only while the estimate's calibrated probability of an "
                             "error below that threshold is at least this; a joint with neither threshold checkable "
                             "says 'cannot be checked now (low confidence)' and is never raised (a level raised "
                             "before is held until a check clears it)"),
    "diagnostics_period_s": (1.0, "period of /diagnostics (s); a level change is published at once"),
    "encoder_timeout_s": (1.0, "no joint_states for this long (s): joint statuses STALE"),
    "image_timeout_s": (2.0, "no images for this long (s): pipeline and joint statuses STALE"),
    "input_problem_hold_s": (5.0, "an input problem (bad image, bad joint_states, ...) keeps the pipeline at "
                                  "WARN for this long (s)"),
    "onnx_threads": (2, "onnxruntime intra-op threads of each network (they do not busy-wait between frames)"),
    "overlap_fovea": (True, "while the wrist stands nearly still, read the wrist fovea at the previous frame's "
                            "anchor beside the first stage (two cores at once) and keep it only if this frame's "
                            "first stage agrees within 1 cm; false: always one after the other"),
    "scheduling": ("auto", "'sequential': one frame at a time (the lowest latency while a frame's work fits in the "
                           "camera period); 'pipelined': two worker threads, the first network reads frame k+1 "
                           "while frame k's fovea and fit run (keeps up with a faster camera); 'auto': one frame "
                           "at a time, pipelined while images are being dropped"),
    "fit_mode": ("refine", "pose fitting: 'paper' (estimator + optimizer) or 'refine' (plus robust joint "
                           "least squares)"),
    "image_reliability": ("reliable", "QoS reliability of the image subscription: reliable (default camera "
                                      "drivers; Fast DDS loses most large frames over best effort) or best_effort "
                                      "(needed for a best-effort publisher)"),
    "publish_debug_image": (True, "publish ~/debug_image, the operator overlay (only drawn while subscribed)"),
    "debug_image_max_hz": (10.0, "~/debug_image is drawn at most this often (Hz; an operator view needs no more, "
                                 "and each drawing costs the worker time; 0: every frame)"),
    "publish_points": (True, "publish ~/points, the predicted cloud (only built while subscribed)"),
}.items()}


def defaults() -> dict[str, object]:
    """Every parameter at its default (a fresh copy: lists may be changed by the caller)."""
    return {k: copy.deepcopy(p.default) for k, p in PARAMETERS.items()}


def unknown(names: Iterable[str]) -> list[str]:
    """The names among ``names`` that are no parameter of the node (sorted)."""
    return sorted(set(names) - set(PARAMETERS))


def resolve(given: Mapping[str, object] | None = None) -> dict[str, object]:
    """The defaults with ``given`` over them; a name the node does not have is a :class:`ParameterError`."""
    given = dict(given or {})
    bad = unknown(given)
    if bad:
        raise ParameterError(f"not parameters of the {NODE_NAME} node: {', '.join(bad)} "
                             f"(armpose_ros.params lists those it has)")
    return defaults() | given


# --- the dashboard node (``ros2 run armpose_ros dashboard``): its own process, read once at start-up -------------
DASHBOARD_NODE_NAME = "armpose_dashboard"
DASHBOARD_PARAMETERS: dict[str, Param] = {k: _p(*v) for k, v in {
    "host": ("127.0.0.1", "address the web page is served on; loopback by default. Any other address needs a token "
                          "(start-up is refused without one)"),
    "port": (8080, "TCP port of the web page (0: any free port; the log says which)"),
    "token": ("", "access token: every request must carry it (?token=, a Bearer header, or the cookie the page "
                  "sets); empty: the ARMPOSE_DASHBOARD_TOKEN environment variable, else none (loopback only)"),
    "estimator_name": (NODE_NAME, "the estimator node whose statuses are shown (their names start with it)"),
    "image_topic": ("/image", "the camera images the estimator reads (sensor_msgs/Image): the live view, on which "
                              "the page draws the skeletons (the estimator draws nothing for it)"),
    "estimate_topic": (f"/{NODE_NAME}/joint_states", "the estimator's estimate (sensor_msgs/JointState): the "
                                                     "camera's skeleton, drawn on the image of its stamp"),
    "encoder_topic": ("/joint_states", "the encoders (sensor_msgs/JointState): the encoder's skeleton"),
    "camera_config": ("", "camera YAML the skeletons are projected with; empty: config/camera.yaml, as the "
                          "estimator's default"),
    "model_path": ("", "the model whose metadata holds the robot's kinematics; empty: the shipped model, as the "
                       "estimator's default"),
    "max_fps": (10.0, "live view: at most this many JPEG frames a second to each browser"),
    "jpeg_quality": (80, "live view: JPEG quality (1-100)"),
    "live_view_scale": (0.5, "live view: the image is scaled by this before it is sent (1.0: full size); half size "
                             "costs the browser a quarter of the decoding"),
    "history_s": (600.0, "seconds of per-joint discrepancy history kept for the strip charts"),
    "alarm_log_size": (500, "alarms kept in the alarm log (the oldest are dropped)"),
    "estimator_timeout_s": (3.0, "no diagnostics from the estimator for this long (s): the page's banner says it "
                                 "is gone"),
    "image_timeout_s": (2.0, "no live image for this long (s): the live view says so"),
    "nice": (19, "the dashboard process lowers its CPU priority by this much (os.nice) so that on a busy machine the "
                 "estimator comes first (0: not)"),
}.items()}
