# Integration test: the joint 1 encoder sticks at t = 1 s while joint 1 keeps sweeping -> ERROR on joint 1.
name: test_stuck_j1
duration: 4.0
seed: 103
compression: zstd
trajectory: {kind: sweep, joints: [1], amplitude_deg: 35, speed_fraction: 0.15, pause: 0.1}
faults:
  - {kind: stuck, joint: 1, start: 1.0, end: 4.0}
