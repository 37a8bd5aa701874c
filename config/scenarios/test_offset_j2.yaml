# Integration test: a 10 degree offset on joint 2 from t = 1 s -> ERROR on joint 2 alone within 1 s.
name: test_offset_j2
duration: 3.5
seed: 102
compression: zstd
trajectory: {kind: smooth, speed_fraction: 0.2, max_step_deg: 40}
faults:
  - {kind: offset, joint: 2, start: 1.0, end: 3.5, size: 10.0}
