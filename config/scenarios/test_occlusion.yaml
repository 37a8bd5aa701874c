# Integration test: an occluder hides the wrist from t = 0.5 s -> low confidence on joints 5-6, no ERROR.
name: test_occlusion
duration: 3.0
seed: 105
compression: zstd
trajectory: {kind: smooth, speed_fraction: 0.15, max_step_deg: 30}
occlusions:
  - {start: 0.5, end: 3.0, target: wrist, size: 0.14, position: 0.55}
