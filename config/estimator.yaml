# Parameters of the armpose_ros estimator node (ros2 run armpose_ros estimator).
# Load with:  ros2 run armpose_ros estimator --ros-args --params-file <share>/config/estimator.yaml
# or through launch/estimator.launch.py.  All parameters are read once at start-up.
armpose_estimator:
  ros__parameters:
    # Model and camera. Empty: the installed share folder's models/kr6r900sixx.onnx
    # (its .json metadata beside it) and config/camera.yaml, else the source tree's.
    model_path: ""
    camera_config: ""
    robot_name: kuka_kr6r900sixx        # the model metadata must be for this robot ("" = no check)
    # The robot's joints (the model's order): the names published on ~/joint_states.
    joint_names: [joint_a1, joint_a2, joint_a3, joint_a4, joint_a5, joint_a6]
    # The same joints' names in the incoming joint_states (same order); e.g. a prefixed
    # driver: [kr6_joint_a1, ...]. Other joints in the message are ignored.
    encoder_joint_names: [joint_a1, joint_a2, joint_a3, joint_a4, joint_a5, joint_a6]
    base_frame: base_link
    hardware_id: kuka_kr6r900sixx

    # Pairing images with encoder data by header.stamp.
    sync_tolerance_s: 0.05              # max distance (s) of the encoder samples used from an image stamp
    sync_wait_s: 0.02                   # wait this long for an encoder sample newer than the image stamp
    encoder_history_s: 2.0

    # Fault thresholds per joint (a1..a6), on |wrap(estimate - encoder)| in degrees: the quiet set tuned
    # on healthy bags by false alarms over time (reports/monitor_tuning.md: the smallest thresholds with at
    # most 0.1 false alarms a minute per joint; 179 / 180: never raised). The model's absolute error is
    # several degrees on joints 1-3 and tens on the wrist, so these catch only gross faults (a stuck
    # encoder while the arm moves, a large drift); small offsets are the step check's (below).
    warn_threshold_deg: [19.0, 30.0, 160.0, 179.0, 130.0, 100.0]
    error_threshold_deg: [28.0, 40.0, 180.0, 180.0, 180.0, 175.0]
    persistence_s: 0.5                  # exceeded this long (image-stamp time) before a level is raised
    clear_fraction: 0.7                 # hysteresis: clears below 0.7 x threshold ...
    clear_time_s: 1.0                   # ... held this long
    # A threshold is checked only while P(|estimate error| < threshold) >= min_confidence (from the
    # calibrated confidence); a joint with neither checkable: "cannot be checked now (low confidence)".
    min_confidence: 0.99

    # Step check: an encoder offset is a jump of the encoder against the camera. WARN / ERROR when the
    # encoder itself jumps (step_encoder_fraction of the threshold between two joint_states samples,
    # beyond its constant-velocity prediction) and the median signed discrepancy of the last step_window_s moves by the
    # threshold from its median over the step_baseline_s before, for step_persistence_s. It clears when
    # the encoder jumps back, or after step_hold_s (the event stays in "last step alarm"). 180: off
    # (ERROR: WARN only). Chosen on 12 bags of another seed (docs/performance.md, run step;
    # the held-out result: benchmarks/results/fault_detection.md). The wrist's step check warns only:
    # its camera reading is too loose to call an ERROR on.
    step_warn_threshold_deg: [3.0, 3.0, 3.0, 5.0, 5.0, 180.0]
    step_error_threshold_deg: [8.0, 8.0, 8.0, 180.0, 180.0, 180.0]
    step_window_s: 0.5
    step_baseline_s: 2.0
    step_persistence_s: 0.3
    step_hold_s: 5.0
    step_encoder_fraction: 0.5
    # The encoder's jumps are measured on its full-rate stream; a jump of the step WARN threshold between
    # two samples (no arm moves like that) raises WARN at once, whatever the camera says.
    step_jump_warn: true
    step_min_confidence: 0.0

    # Evidence check: the median, over a window, of the discrepancy of a fit seeded at the encoder's pose;
    # for the faults an encoder cannot see in itself (an offset present since start-up, a slow drift).
    # Thresholds from healthy replays (benchmarks/offset_recovery.md: 0.63 false WARNs per 10 held-out minutes).
    evidence_short_s: 10.0
    evidence_long_s: 60.0
    evidence_short_warn_deg: [7.0, 5.0, 12.5, 45.0, 56.0, 37.5]
    evidence_long_warn_deg: [4.0, 3.5, 5.5, 24.0, 9.5, 12.5]
    evidence_error_factor: 2.0
    evidence_min_fill: 0.8

    # Diagnostics.
    diagnostics_period_s: 1.0           # and at once on every level change
    encoder_timeout_s: 1.0              # no joint_states this long: joint statuses STALE
    image_timeout_s: 2.0                # no images this long: STALE
    input_problem_hold_s: 5.0           # a bad input keeps the pipeline status at WARN this long

    # Runtime.
    # onnxruntime intra-op threads; they do not busy-wait between frames (benchmarks/node_latency.py,
    # shipped model, on the Intel Xeon of 2026-12-13: end-to-end p50 19 ms with 2 threads, 22 ms with 1;
    # 48 ms with 2 spinning threads).
    onnx_threads: 2
    # While the wrist stands nearly still, the wrist fovea is read at the previous frame's anchor beside
    # the first stage and kept when this frame's first stage agrees within 1 cm; otherwise, and with false,
    # the two run one after the other (rendered 30 Hz sequences: half the frames, 1.5-2 ms less a frame).
    overlap_fovea: true
    # auto | sequential | pipelined. sequential: one frame at a time, the lowest latency while a frame's
    # work fits in the camera period. pipelined: two worker threads, the first network reads the newest
    # frame while the fovea and the fit of the frame before run (overlap_fovea is then moot); it keeps up
    # with a camera faster than one frame at a time can. auto: one frame at a time, pipelined while images
    # are being dropped (more than 2 of the last 30), one frame at a time tried again after 5 s pipelined,
    # then after twice as long each time the try drops again (see README, "Latency").
    scheduling: auto
    fit_mode: refine                    # paper | refine
    # reliable | best_effort. A reliable subscription needs a reliable publisher (image_transport's
    # default); best_effort matches any publisher, but Fast DDS with its default configuration loses
    # most 640x480 frames over best effort (larger than its shared-memory segment, they go through
    # fragmented UDP). The pipeline status reports incompatible QoS and frames lost in transport.
    image_reliability: reliable
    publish_debug_image: true           # ~/debug_image, drawn only while someone subscribes
    debug_image_max_hz: 10.0            # ... and at most this often (0: every frame)
    publish_points: true                # ~/points, built only while someone subscribes
