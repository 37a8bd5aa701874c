# A quieter set of fault-monitor thresholds (deg) for the estimator node, tuned on healthy bags by
# false alarms over time (python -m training.tune_monitor; reports/monitor_tuning.md). Load it after
# the main file, it overrides the thresholds only:
#   ros2 run armpose_ros estimator --ros-args --params-file <share>/config/estimator.yaml \
#       --params-file <share>/config/monitor_quiet.yaml
# Offline on the long fault-detection run: 6 false alarms in 12 healthy minutes (4 at ERROR) against
# 22 (7) with the defaults, but fewer faults found: a 10 deg offset on joint 2 stays below ERROR, and
# joint 4 is never raised (179 / 180).
armpose_estimator:
  ros__parameters:
    warn_threshold_deg: [7.0, 10.0, 60.0, 179.0, 90.0, 100.0]
    error_threshold_deg: [10.0, 14.0, 82.0, 180.0, 125.0, 138.0]
