# A quieter set of fault-monitor thresholds (deg) for the estimator node, tuned on healthy bags by
# false alarms over time (python -m training.tune_monitor; reports/monitor_tuning.md). Load it after
# the main file, it overrides the thresholds only:
#   ros2 run armpose_ros estimator --ros-args --params-file <share>/config/estimator.yaml \
#       --params-file <share>/config/monitor_quiet.yaml
# Offline on the long fault-detection run: 3 false alarms in 12 healthy minutes (none at ERROR)
# against 22 (7 at ERROR) with the defaults, but it finds almost nothing: no offset, drift or noise
# burst, 9 of 20 stuck encoders, the dropouts (STALE). 179 / 180: never raised.
armpose_estimator:
  ros__parameters:
    warn_threshold_deg: [19.0, 30.0, 160.0, 179.0, 130.0, 100.0]
    error_threshold_deg: [28.0, 40.0, 180.0, 180.0, 180.0, 175.0]
