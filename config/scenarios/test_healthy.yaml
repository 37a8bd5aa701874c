# Integration test (test/test_bag_integration.py): healthy smooth motion, no fault -> no ERROR.
name: test_healthy
duration: 3.0
seed: 101
compression: zstd
trajectory: {kind: smooth, speed_fraction: 0.2, max_step_deg: 40}
