# The bundled demo (make demo): a 42 s pick-and-place cycle seen by the default camera: joint 2's encoder off
# from the first frame (a lost mastering, re-mastered at 12 s), an occluded wrist, then one fault of each other kind.
# `make demo` renders it into data/bags/demo once
# (python -m offline.bags.scenario config/scenarios/demo.yaml --out data/bags/demo).
name: demo
description: joint 2's encoder off since start-up, an occluded wrist, then one encoder fault of each other kind
duration: 42.0
seed: 7
compression: zstd
trajectory:
  kind: pick_and_place
  pause_s: 0.8
  speed_fraction: 0.25
occlusions:
  - {start: 2.0, end: 5.0, target: wrist, size: 0.12, position: 0.55}
faults:
  # a lost mastering: joint 2 reads 10 deg off from the first frame and never jumps (the evidence check), until the
  # encoder is mastered again at 12 s
  - {kind: offset, joint: 2, start: 0.0, end: 12.0, size: 10.0}    # deg
  - {kind: offset, joint: 3, start: 14.5, end: 17.5, size: 10.0}   # deg: a jump (the step check)
  - {kind: stuck, joint: 1, start: 20.0, end: 23.0}                # joint 1 travels to the place station meanwhile
  - {kind: noise, joint: 5, start: 24.5, end: 27.5, size: 30.0}    # sigma, deg
  - {kind: drift, joint: 3, start: 30.0, end: 34.0, size: 4.0}     # deg/s
  - {kind: dropout, start: 37.0, end: 39.0}                        # no joint_states at all
