# The soak benchmark (benchmarks/soak.py): 20 s of healthy motion, replayed in a loop for 30 minutes
# with shifted stamps.
name: soak
duration: 20.0
seed: 201
compression: zstd
trajectory: {kind: smooth, speed_fraction: 0.25}
