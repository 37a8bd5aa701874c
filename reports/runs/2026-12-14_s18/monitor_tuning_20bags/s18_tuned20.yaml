# thresholds tune_monitor chose for run s18 on 20 healthy bags (plan seeds 1 and 2, 37.5 min)
armpose_estimator:
  ros__parameters:
    warn_threshold_deg: [179.0, 26.0, 65.0, 170.0, 140.0, 100.0]
    error_threshold_deg: [180.0, 35.0, 88.0, 180.0, 180.0, 180.0]
