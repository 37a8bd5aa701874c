# The bundled demo (make demo): a 32 s pick-and-place cycle seen by the default camera, with one
# fault of every kind and an occluded wrist. `make demo` renders it into data/bags/demo once
# (python -m offline.bags.scenario config/scenarios/demo.yaml --out data/bags/demo).
name: demo
description: pick-and-place cycle, an occluded wrist, then one encoder fault of each kind
duration: 32.0
seed: 7
compression: zstd
trajectory:
  kind: pick_and_place
  pause_s: 0.8
  speed_fraction: 0.25
occlusions:
  - {start: 2.0, end: 5.0, target: wrist, size: 0.12, position: 0.55}
faults:
  - {kind: offset, joint: 2, start: 6.0, end: 9.0, size: 10.0}     # deg
  - {kind: stuck, joint: 1, start: 11.0, end: 14.0}                # joint 1 travels to the place station at 11.5 s
  - {kind: noise, joint: 5, start: 15.5, end: 18.5, size: 30.0}    # sigma, deg
  - {kind: drift, joint: 3, start: 20.0, end: 24.0, size: 4.0}     # deg/s
  - {kind: dropout, start: 27.0, end: 29.0}                        # no joint_states at all
