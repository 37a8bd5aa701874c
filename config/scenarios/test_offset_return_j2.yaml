# Integration test: a 10 degree offset on joint 2 from 1 s to 4 s (the demo's offset, shorter): ERROR within 1 s,
# held while the offset lasts, and the encoder's return to the truth at 4 s raises no alarm of its own.
name: test_offset_return_j2
duration: 7.0
seed: 105
compression: zstd
trajectory: {kind: smooth, speed_fraction: 0.2, max_step_deg: 40}
faults:
  - {kind: offset, joint: 2, start: 1.0, end: 4.0, size: 10.0}
