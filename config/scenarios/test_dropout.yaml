# Integration test: joint_states stop at t = 1 s -> the joint statuses go STALE, saying why.
name: test_dropout
duration: 3.5
seed: 104
compression: zstd
trajectory: {kind: smooth, speed_fraction: 0.2, max_step_deg: 40}
faults:
  - {kind: dropout, start: 1.0, end: 3.5}
