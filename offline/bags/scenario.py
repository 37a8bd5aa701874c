"""Fault-injection scenarios: a scenario YAML rendered into a rosbag2 bag for replay tests.

    python -m offline.bags.scenario config/scenarios/demo.yaml --out data/bags/demo
    python -m offline.bags.scenario config/scenarios/demo.yaml --out /tmp/demo_db3 --storage sqlite3 --workers 2

A bag (rosbag2 version 9, mcap by default, sqlite3 on request, ``metadata.yaml`` for
``ros2 bag info``) holds, on the scenario's time axis ``stamp = start_time + t``:

=============================  ========================  ===========================================
``topics.image``               sensor_msgs/Image          640x480 rgb8 at ``rates.image`` (30 Hz), header
  (/camera/image_raw)                                     stamp and ``frame_id``; recorded ``image_latency_s``
                                                          after its stamp, like a real camera driver
``topics.joint_states``        sensor_msgs/JointState     the encoders at ``rates.joint_states`` (100 Hz),
  (/joint_states)                                         with the injected faults
``topics.ground_truth``        sensor_msgs/JointState     the true joint angles (and velocities), same stamps
  (/ground_truth/joint_states)
``topics.faults``              std_msgs/String            the ground truth as JSON (faults, occlusions), once
  (/ground_truth/faults)                                  at the start, transient local
=============================  ========================  ===========================================

and ``faults.json`` (the same JSON) in the bag folder.

Scenario YAML (``config/scenarios/*.yaml``; every key optional except where noted)::

    name: demo
    duration: 32.0                 # s (required)
    seed: 7                        # the trajectory, the scene, the noise: all from this seed
    start_time: 1767225600.0       # epoch seconds of t = 0
    rates: {image: 30.0, joint_states: 100.0}
    image_latency_s: 0.03
    frame_id: camera_optical_frame
    topics: {image: /camera/image_raw, joint_states: /joint_states,
             ground_truth: /ground_truth/joint_states, faults: /ground_truth/faults}
    storage: mcap                  # mcap | sqlite3
    compression: none              # none | zstd (mcap chunk compression)
    images: render                 # render (MuJoCo, the training randomization) | blank (grey frames)
    encoder_noise_deg: 0.0         # white noise on every healthy encoder sample
    trajectory:
      kind: smooth                 # smooth | sweep | pick_and_place | via_points
      # smooth: speed_fraction 0.25, max_step_deg 60, dwell [0.2, 0.8], start (deg) or null
      # sweep: joints [1..6], amplitude_deg 35, base (deg), speed_fraction 0.15, pause 0.2
      # pick_and_place: home / pick_above / pick / place_above / place (deg), pause_s 0.8,
      #   speed_fraction 0.25
      # via_points: via [[deg x 6], ...], pauses [s, ...] (one per via point or one for all),
      #   cycle true, speed_fraction 0.25
    randomization:                 # the datagen randomization (config/datagen.yaml), sampled ONCE per
      config: config/datagen.yaml  # scenario: scene, lights, textures, colours, calibration error and the
      overrides: {}                # image degradation stay fixed over the bag; only q changes
    occlusions:                    # an occluder between the camera and a part of the arm
      - {start: 4.0, end: 7.0, target: wrist, size: 0.12, position: 0.55, follow: true}
    faults:                        # encoder faults; joint: 1..6 (or joint_a1..); times in s from t = 0
      - {kind: offset, joint: 2, start: 8, end: 11, size: 10}    # encoder = truth + size (deg)
      - {kind: drift, joint: 3, start: 12, end: 16, size: 3}     # + size deg/s x (t - start)
      - {kind: stuck, joint: 1, start: 17, end: 21}              # holds the value it had at start
      - {kind: noise, joint: 5, start: 22, end: 25, size: 12}    # + gaussian, sigma = size (deg)
      - {kind: dropout, start: 26, end: 28}                      # no joint_states at all (joint: all);
                                                                 # joint: N: that joint left out

Occlusion ``target``: ``wrist`` (link_5, link_6 and the tool), ``link_1`` .. ``link_6`` or
``tool0``; ``position``: where on the camera-to-target ray (0 camera, 1 target); ``size``: the
sphere's radius (m); ``follow``: the occluder moves with the target (else it stays where the
target was at ``start``).  The ground truth lists the joints an occlusion hides
(``joints``: wrist -> 5, 6) and the measured link visibility with and without it.
"""
from __future__ import annotations

import argparse
import copy
import hashlib
import json
import math
import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "0")

import numpy as np  # noqa: E402
import yaml  # noqa: E402

from armpose_ros.params import JOINTS as PARAM_JOINTS  # noqa: E402
from armpose_ros.paths import SOURCE_ROOT, data_file  # noqa: E402

FORMAT = "armpose-scenario-v1"
JOINTS = list(PARAM_JOINTS)
FAULT_KINDS = ("offset", "drift", "stuck", "noise", "dropout")
TRAJECTORY_KINDS = ("smooth", "sweep", "pick_and_place", "via_points")
BASE_RATE = 300.0  # Hz of the sampled trajectory (a multiple of 30 and 100); interpolated in between
WIDTH, HEIGHT = 640, 480
DEFAULT_TOPICS = {"image": "/camera/image_raw", "joint_states": "/joint_states",
                  "ground_truth": "/ground_truth/joint_states", "faults": "/ground_truth/faults"}
PICK_AND_PLACE = {  # deg; a cell with a pick station at +a1 and a place station at -a1
    "home": [0, -90, 90, 0, 30, 0],
    "pick_above": [40, -60, 110, 0, 40, 0],
    "pick": [40, -40, 100, 0, 50, 0],
    "place_above": [-45, -60, 110, 20, 40, 90],
    "place": [-45, -40, 100, 20, 50, 90],
}
OCCLUSION_JOINTS = {"wrist": [5, 6], "link_1": [1], "link_2": [2], "link_3": [3], "link_4": [4], "link_5": [5],
                    "link_6": [6], "tool0": [6]}


class ScenarioError(ValueError):
    """A scenario value is invalid; the message names the key."""


# --------------------------------------------------------------------------------------
# the scenario
# --------------------------------------------------------------------------------------
@dataclass
class Fault:
    kind: str
    joint: int | None  # 1-based; None: all joints (dropout only)
    start: float
    end: float
    size: float = 0.0  # deg (offset, noise sigma) or deg/s (drift)

    def to_dict(self, start_time: float) -> dict:
        return {"kind": self.kind, "joint": self.joint if self.joint is not None else "all",
                "joint_name": JOINTS[self.joint - 1] if self.joint is not None else "all",
                "start": self.start, "end": self.end, "size": self.size,
                "unit": {"offset": "deg", "drift": "deg/s", "noise": "deg (sigma)"}.get(self.kind, ""),
                "start_stamp": start_time + self.start, "end_stamp": start_time + self.end}


@dataclass
class Occlusion:
    start: float
    end: float
    target: str = "wrist"
    size: float = 0.12
    position: float = 0.55
    follow: bool = True
    joints: list[int] = field(default_factory=list)

    def to_dict(self, start_time: float) -> dict:
        return {"start": self.start, "end": self.end, "target": self.target, "size": self.size,
                "position": self.position, "follow": self.follow, "joints": list(self.joints),
                "joint_names": [JOINTS[j - 1] for j in self.joints],
                "start_stamp": start_time + self.start, "end_stamp": start_time + self.end}


@dataclass
class Scenario:
    name: str
    duration: float
    seed: int = 0
    start_time: float = 1767225600.0
    image_rate: float = 30.0
    joint_rate: float = 100.0
    image_latency_s: float = 0.03
    joint_latency_s: float = 0.002
    frame_id: str = "camera_optical_frame"
    topics: dict = field(default_factory=lambda: dict(DEFAULT_TOPICS))
    storage: str = "mcap"
    compression: str = "none"
    images: str = "render"
    encoder_noise_deg: float = 0.0
    trajectory: dict = field(default_factory=lambda: {"kind": "smooth"})
    randomization: dict = field(default_factory=dict)
    occlusions: list[Occlusion] = field(default_factory=list)
    faults: list[Fault] = field(default_factory=list)
    source: dict = field(default_factory=dict)  # the YAML as given (after overrides)

    def hash(self) -> str:
        return hashlib.sha256(json.dumps(self.source, sort_keys=True, default=str).encode()).hexdigest()[:16]

    def ground_truth(self) -> dict:
        return {"format": FORMAT, "scenario": self.name, "scenario_hash": self.hash(), "seed": self.seed,
                "start_time": self.start_time, "duration": self.duration, "joint_names": list(JOINTS),
                "topics": dict(self.topics), "rates": {"image": self.image_rate, "joint_states": self.joint_rate},
                "trajectory": self.trajectory.get("kind", "smooth"),
                "faults": [f.to_dict(self.start_time) for f in self.faults],
                "occlusions": [o.to_dict(self.start_time) for o in self.occlusions]}


_KEYS = {"name", "description", "duration", "seed", "start_time", "rates", "image_latency_s", "joint_latency_s",
         "frame_id", "topics", "storage", "compression", "images", "encoder_noise_deg", "trajectory",
         "randomization", "occlusions", "faults"}


def _num(d, key, default=None, *, path, positive=False, nonneg=False):
    v = d.get(key, default)
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(v):
        raise ScenarioError(f"{path}{key}: expected a number, got {v!r}")
    if positive and v <= 0:
        raise ScenarioError(f"{path}{key}: must be > 0, got {v!r}")
    if nonneg and v < 0:
        raise ScenarioError(f"{path}{key}: must be >= 0, got {v!r}")
    return float(v)


def _joint(v, path, allow_all=False) -> int | None:
    if allow_all and (v is None or v == "all" or v == 0):
        return None
    if isinstance(v, str) and v in JOINTS:
        return JOINTS.index(v) + 1
    if isinstance(v, bool) or not isinstance(v, int) or not 1 <= v <= 6:
        raise ScenarioError(f"{path}joint: expected 1..6 or joint_a1..joint_a6{' or all' if allow_all else ''}, "
                            f"got {v!r}")
    return int(v)


def _merge(a: dict, b: dict) -> dict:
    out = dict(a)
    for k, v in b.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def load_scenario(src, overrides: dict | None = None) -> Scenario:
    """A scenario from a YAML path or a dict (``overrides`` merged over it), fully validated."""
    if isinstance(src, (str, os.PathLike)):
        path = Path(src)
        if not path.is_file():
            alt = SOURCE_ROOT / "config" / "scenarios" / f"{path}.yaml"
            if alt.is_file():
                path = alt
            else:
                raise FileNotFoundError(f"scenario file not found: {src}")
        try:
            d = yaml.safe_load(path.read_text()) or {}
        except yaml.YAMLError as e:
            raise ScenarioError(f"{path} is not valid YAML: {e}") from e
        where = f"{path}: "
        d.setdefault("name", path.stem)
    else:
        d, where = copy.deepcopy(dict(src or {})), ""
    if overrides:
        d = _merge(d, overrides)
    try:
        return _parse(d)
    except ScenarioError as e:
        raise ScenarioError(f"{where}{e}") from None


def _parse(d: dict) -> Scenario:
    if not isinstance(d, dict):
        raise ScenarioError("a scenario must be a mapping")
    unknown = sorted(set(d) - _KEYS)
    if unknown:
        raise ScenarioError(f"unknown key(s) {unknown}; known: {sorted(_KEYS)}")
    if "duration" not in d:
        raise ScenarioError("duration: required (seconds)")
    dur = _num(d, "duration", path="", positive=True)
    rates = d.get("rates") or {}
    if not isinstance(rates, dict) or set(rates) - {"image", "joint_states"}:
        raise ScenarioError(f"rates: expected {{image: Hz, joint_states: Hz}}, got {rates!r}")
    sc = Scenario(name=str(d.get("name", "scenario")), duration=dur,
                  seed=int(_num(d, "seed", 0, path="", nonneg=True)),
                  start_time=_num(d, "start_time", 1767225600.0, path="", positive=True),
                  image_rate=_num(rates, "image", 30.0, path="rates.", positive=True),
                  joint_rate=_num(rates, "joint_states", 100.0, path="rates.", positive=True),
                  image_latency_s=_num(d, "image_latency_s", 0.03, path="", nonneg=True),
                  joint_latency_s=_num(d, "joint_latency_s", 0.002, path="", nonneg=True),
                  frame_id=str(d.get("frame_id", "camera_optical_frame")),
                  encoder_noise_deg=_num(d, "encoder_noise_deg", 0.0, path="", nonneg=True), source=d)
    topics = d.get("topics") or {}
    if not isinstance(topics, dict) or set(topics) - set(DEFAULT_TOPICS):
        raise ScenarioError(f"topics: known keys are {sorted(DEFAULT_TOPICS)}, got {topics!r}")
    sc.topics = {**DEFAULT_TOPICS, **{k: "/" + str(v).lstrip("/") for k, v in topics.items()}}
    if len(set(sc.topics.values())) != len(sc.topics):
        raise ScenarioError(f"topics: every topic needs its own name, got {sc.topics}")
    sc.storage = str(d.get("storage", "mcap")).lower()
    if sc.storage not in ("mcap", "sqlite3"):
        raise ScenarioError(f"storage: mcap or sqlite3, got {sc.storage!r}")
    sc.compression = str(d.get("compression", "none")).lower()
    if sc.compression not in ("none", "zstd"):
        raise ScenarioError(f"compression: none or zstd, got {sc.compression!r}")
    if sc.compression == "zstd" and sc.storage != "mcap":
        raise ScenarioError("compression: zstd needs storage: mcap (chunk compression)")
    sc.images = str(d.get("images", "render"))
    if sc.images not in ("render", "blank"):
        raise ScenarioError(f"images: render or blank, got {sc.images!r}")
    tr = d.get("trajectory") or {"kind": "smooth"}
    if not isinstance(tr, dict) or tr.get("kind", "smooth") not in TRAJECTORY_KINDS:
        raise ScenarioError(f"trajectory.kind: one of {', '.join(TRAJECTORY_KINDS)}, got "
                            f"{tr.get('kind') if isinstance(tr, dict) else tr!r}")
    sc.trajectory = {"kind": "smooth", **tr}
    rnd = d.get("randomization") or {}
    if not isinstance(rnd, dict) or set(rnd) - {"config", "overrides"}:
        raise ScenarioError(f"randomization: keys config and overrides, got {rnd!r}")
    sc.randomization = rnd
    for i, f in enumerate(d.get("faults") or []):
        p = f"faults[{i}]."
        if not isinstance(f, dict):
            raise ScenarioError(f"faults[{i}]: expected a mapping, got {f!r}")
        bad = sorted(set(f) - {"kind", "joint", "start", "end", "size"})
        if bad:
            raise ScenarioError(f"{p[:-1]}: unknown key(s) {bad}; known: kind, joint, start, end, size")
        kind = f.get("kind")
        if kind not in FAULT_KINDS:
            raise ScenarioError(f"{p}kind: one of {', '.join(FAULT_KINDS)}, got {kind!r}")
        joint = _joint(f.get("joint"), p, allow_all=kind == "dropout")
        start, end = _num(f, "start", path=p, nonneg=True), _num(f, "end", path=p, positive=True)
        if end <= start:
            raise ScenarioError(f"{p}end ({end}) must be after start ({start})")
        if start >= dur:
            raise ScenarioError(f"{p}start ({start}) is not before the end of the scenario ({dur} s)")
        size = 0.0
        if kind in ("offset", "drift", "noise"):
            if "size" not in f:
                raise ScenarioError(f"{p}size: required for {kind} ("
                                    + {"offset": "deg", "drift": "deg/s", "noise": "sigma, deg"}[kind] + ")")
            size = _num(f, "size", path=p, nonneg=kind == "noise")
        sc.faults.append(Fault(kind, joint, start, min(end, dur), size))
    for i, o in enumerate(d.get("occlusions") or []):
        p = f"occlusions[{i}]."
        if not isinstance(o, dict):
            raise ScenarioError(f"occlusions[{i}]: expected a mapping, got {o!r}")
        bad = sorted(set(o) - {"start", "end", "target", "size", "position", "follow", "joints"})
        if bad:
            raise ScenarioError(f"{p[:-1]}: unknown key(s) {bad}")
        target = str(o.get("target", "wrist"))
        if target not in OCCLUSION_JOINTS:
            raise ScenarioError(f"{p}target: one of {', '.join(OCCLUSION_JOINTS)}, got {target!r}")
        start, end = _num(o, "start", path=p, nonneg=True), _num(o, "end", path=p, positive=True)
        if end <= start:
            raise ScenarioError(f"{p}end ({end}) must be after start ({start})")
        pos = _num(o, "position", 0.55, path=p)
        if not 0.05 <= pos <= 0.95:
            raise ScenarioError(f"{p}position: in [0.05, 0.95] (fraction of the camera-to-target ray), got {pos}")
        joints = o.get("joints", OCCLUSION_JOINTS[target])
        sc.occlusions.append(Occlusion(start, min(end, dur), target, _num(o, "size", 0.12, path=p, positive=True),
                                       pos, bool(o.get("follow", True)),
                                       [_joint(j, p) for j in joints]))
    return sc


# --------------------------------------------------------------------------------------
# trajectories
# --------------------------------------------------------------------------------------
@dataclass
class Motion:
    """The true joint motion, sampled at ``BASE_RATE`` and linearly interpolated in between."""

    t: np.ndarray  # (T,)
    q: np.ndarray  # (T, 6) rad

    def at(self, times) -> np.ndarray:
        times = np.atleast_1d(np.asarray(times, float))
        return np.stack([np.interp(times, self.t, self.q[:, j]) for j in range(self.q.shape[1])], axis=1)

    def velocity(self, times) -> np.ndarray:
        qd = np.gradient(self.q, self.t, axis=0) if len(self.t) > 1 else np.zeros_like(self.q)
        times = np.atleast_1d(np.asarray(times, float))
        return np.stack([np.interp(times, self.t, qd[:, j]) for j in range(qd.shape[1])], axis=1)


def _deg_pose(v, key) -> np.ndarray:
    if not isinstance(v, (list, tuple)) or len(v) != 6:
        raise ScenarioError(f"trajectory.{key}: expected 6 joint angles in degrees, got {v!r}")
    try:
        return np.radians(np.asarray(v, dtype=float))
    except (TypeError, ValueError) as e:
        raise ScenarioError(f"trajectory.{key}: expected numbers, got {v!r}") from e


def via_trajectory(checker, vias, pauses, duration: float, rate: float = BASE_RATE, speed_fraction: float = 0.25,
                   min_segment: float = 0.6, cycle: bool = True, names=None) -> Motion:
    """Minimum-jerk point-to-point moves through ``vias`` (rad), with a pause after each, repeated
    (``cycle``) until ``duration``; every sample checked for validity (limits, self and floor)."""
    from offline.sim.poses import _min_jerk

    vias = [np.asarray(v, float) for v in vias]
    names = names or [f"via[{i}]" for i in range(len(vias))]
    pauses = list(pauses)
    for v, n in zip(vias, names, strict=True):
        if not checker.valid(v)[0]:
            raise ScenarioError(f"trajectory: pose {n} = {np.round(np.degrees(v), 1).tolist()} deg is not valid "
                                "(outside the joint limits, self-collision or below the floor)")
    vmax = np.array([j.velocity for j in checker.model.revolute], float)
    vmax = np.where(vmax > 0, vmax, np.radians(180.0)) * speed_fraction
    dt = 1.0 / rate
    ts, qs = [0.0], [vias[0]]
    t, k = 0.0, 0
    checked: dict[tuple[int, int], bool] = {}
    if len(vias) == 1:
        n = int(np.ceil(duration / dt))
        return Motion(np.arange(n + 1) * dt, np.repeat(vias[0][None], n + 1, axis=0))
    while t < duration:
        i, j = k % len(vias), (k + 1) % len(vias)
        if not cycle and k + 1 >= len(vias):  # hold the last pose
            n = int(np.ceil((duration - t) / dt))
            ts.extend(t + np.arange(1, n + 1) * dt)
            qs.extend([vias[-1]] * n)
            break
        q0, q1 = vias[i], vias[j]
        T = max(min_segment, float(np.max(1.875 * np.abs(q1 - q0) / vmax)))
        n = max(1, int(np.ceil(T / dt)))
        s = np.arange(1, n + 1) / n
        pos, _vel = _min_jerk(s)
        seg = q0 + pos[:, None] * (q1 - q0)
        if (i, j) not in checked:
            checked[(i, j)] = bool(checker.valid(seg).all())
        if not checked[(i, j)]:
            raise ScenarioError(f"trajectory: the move from {names[i]} to {names[j]} passes through invalid poses "
                                "(self-collision or the floor); add a via point in between")
        ts.extend(t + np.arange(1, n + 1) * dt)
        qs.extend(seg)
        t += n * dt
        hold = int(round(pauses[j % len(pauses)] / dt)) if pauses else 0
        ts.extend(t + np.arange(1, hold + 1) * dt)
        qs.extend([q1] * hold)
        t += hold * dt
        k += 1
    return Motion(np.asarray(ts), np.asarray(qs))


def make_motion(sc: Scenario, checker=None) -> Motion:
    """The scenario's true joint motion over [0, duration]."""
    from offline.sim.poses import PoseChecker, smooth_trajectory

    tr = dict(sc.trajectory)
    kind = tr.pop("kind", "smooth")
    if checker is None:
        checker = PoseChecker(_tool(sc))
    rng = np.random.default_rng([sc.seed, 0x7A1])
    p = "trajectory."

    def num(key, default, **kw):
        return _num(tr, key, default, path=p, **kw)

    def check_keys(known):
        bad = sorted(set(tr) - set(known))
        if bad:
            raise ScenarioError(f"trajectory ({kind}): unknown key(s) {bad}; known: {sorted(known)}")

    if kind == "smooth":
        check_keys({"speed_fraction", "max_step_deg", "dwell", "min_segment", "start"})
        start = _deg_pose(tr["start"], "start") if tr.get("start") is not None else None
        dwell = tr.get("dwell", [0.2, 0.8])
        if not (isinstance(dwell, (list, tuple)) and len(dwell) == 2 and 0 <= dwell[0] <= dwell[1]):
            raise ScenarioError(f"trajectory.dwell: expected [low, high] seconds, got {dwell!r}")
        try:
            tj = smooth_trajectory(checker, rng, sc.duration, rate=BASE_RATE, start=start,
                                   speed_fraction=num("speed_fraction", 0.25, positive=True),
                                   max_step_deg=num("max_step_deg", 60.0, positive=True), dwell=tuple(dwell),
                                   min_segment=num("min_segment", 0.6, positive=True))
        except ValueError as e:
            raise ScenarioError(f"trajectory: {e}") from e
        return Motion(tj.t, tj.q)
    if kind == "sweep":
        check_keys({"joints", "amplitude_deg", "base", "speed_fraction", "pause"})
        joints = [_joint(j, p) for j in tr.get("joints", [1, 2, 3, 4, 5, 6])]
        if not joints:
            raise ScenarioError("trajectory.joints: at least one joint")
        base = _deg_pose(tr.get("base", [0, -90, 90, 0, 30, 0]), "base")
        amp = np.radians(num("amplitude_deg", 35.0, positive=True))
        vias, names = [base], ["base"]
        for j in joints:
            a = amp
            for _ in range(6):  # shrink the amplitude until both ends and the moves are valid
                lo, hi = base.copy(), base.copy()
                hi[j - 1] = min(base[j - 1] + a, checker.upper[j - 1])
                lo[j - 1] = max(base[j - 1] - a, checker.lower[j - 1])
                path = np.linspace(lo, hi, 41)
                if checker.valid(path).all():
                    break
                a *= 0.7
            else:
                raise ScenarioError(f"trajectory: joint {j} cannot sweep around the base pose (invalid poses)")
            vias += [hi, lo, base]
            names += [f"joint {j} high", f"joint {j} low", "base"]
        pause = num("pause", 0.2, nonneg=True)
        return via_trajectory(checker, vias, [pause], sc.duration, speed_fraction=num("speed_fraction", 0.15,
                                                                                     positive=True),
                              names=names, min_segment=0.4)
    if kind == "pick_and_place":
        check_keys(set(PICK_AND_PLACE) | {"pause_s", "speed_fraction"})
        P = {k: _deg_pose(tr.get(k, v), k) for k, v in PICK_AND_PLACE.items()}
        order = ["home", "pick_above", "pick", "pick_above", "place_above", "place", "place_above"]
        pause = num("pause_s", 0.8, nonneg=True)
        pauses = [0.3, 0.1, pause, 0.1, 0.1, pause, 0.1]
        return via_trajectory(checker, [P[k] for k in order], pauses, sc.duration,
                              speed_fraction=num("speed_fraction", 0.25, positive=True), names=order)
    # via_points
    check_keys({"via", "pauses", "cycle", "speed_fraction"})
    via = tr.get("via")
    if not isinstance(via, list) or not via:
        raise ScenarioError("trajectory.via: a list of poses (6 angles in degrees each)")
    vias = [_deg_pose(v, f"via[{i}]") for i, v in enumerate(via)]
    pauses = tr.get("pauses", [0.3])
    pauses = [pauses] if isinstance(pauses, (int, float)) else list(pauses)
    return via_trajectory(checker, vias, pauses, sc.duration, cycle=bool(tr.get("cycle", True)),
                          speed_fraction=num("speed_fraction", 0.25, positive=True))


# --------------------------------------------------------------------------------------
# encoders
# --------------------------------------------------------------------------------------
@dataclass
class EncoderStream:
    t: np.ndarray  # (n,) s from t = 0
    q: np.ndarray  # (n, 6) rad, the encoder values (faults applied)
    truth: np.ndarray  # (n, 6) rad
    present: np.ndarray  # (n, 6) bool: the joint is in the message
    sent: np.ndarray  # (n,) bool: the message exists


def sample_times(rate: float, duration: float) -> np.ndarray:
    n = int(math.floor(duration * rate + 1e-9)) + 1
    return np.arange(n) / rate


def encoder_stream(sc: Scenario, motion: Motion) -> EncoderStream:
    """The encoder samples at ``rates.joint_states`` with the scenario's faults applied, in order."""
    t = sample_times(sc.joint_rate, sc.duration)
    truth = motion.at(t)
    q = truth.copy()
    rng = np.random.default_rng([sc.seed, 0xE4C])
    if sc.encoder_noise_deg > 0:
        q += rng.normal(0.0, math.radians(sc.encoder_noise_deg), q.shape)
    present = np.ones(q.shape, bool)
    sent = np.ones(len(t), bool)
    for f in sc.faults:
        m = (t >= f.start - 1e-9) & (t < f.end - 1e-9)
        if not m.any():
            continue
        j = None if f.joint is None else f.joint - 1
        if f.kind == "offset":
            q[m, j] += math.radians(f.size)
        elif f.kind == "drift":
            q[m, j] += math.radians(f.size) * (t[m] - f.start)
        elif f.kind == "stuck":
            q[m, j] = q[np.flatnonzero(m)[0], j]
        elif f.kind == "noise":
            q[m, j] += rng.normal(0.0, math.radians(f.size), int(m.sum()))
        elif f.kind == "dropout":
            if j is None:
                sent[m] = False
            else:
                present[m, j] = False
    return EncoderStream(t, q, truth, present, sent)


def _tool(sc: Scenario) -> str:
    ov = (sc.randomization.get("overrides") or {}).get("render", {}) or {}
    if "tool" in ov:
        return str(ov["tool"])
    cfg_path = sc.randomization.get("config")
    p = Path(cfg_path) if cfg_path else data_file("config", "datagen.yaml")
    if not p.is_absolute() and not p.exists():
        p = SOURCE_ROOT / p
    try:
        return str((yaml.safe_load(p.read_text()) or {}).get("render", {}).get("tool", "gripper"))
    except OSError:
        return "gripper"


# --------------------------------------------------------------------------------------
# rendering: one scene per scenario, only q (and the occluders) change
# --------------------------------------------------------------------------------------
class ScenarioRenderer:
    """Renders the scenario's 640x480 frames with one randomized scene for the whole bag."""

    def __init__(self, sc: Scenario, motion: Motion):
        from dataclasses import replace

        from offline.sim.datagen import SampleGenerator, prepare, resolve_path
        from offline.sim.randomization import BlurConfig, NoiseConfig, jitter_camera, load_config, sample_scene

        self.sc, self.motion = sc, motion
        rnd = sc.randomization
        overrides = _merge({"distractors": {"occluder_prob": 0.0}}, rnd.get("overrides") or {})
        overrides = _merge(overrides, {"render": {"width": WIDTH, "height": HEIGHT, "crop": "full"}})
        cfg_path = resolve_path(rnd["config"]) if rnd.get("config") else data_file("config", "datagen.yaml")
        try:
            cfg = load_config(cfg_path, overrides)
        except ValueError as e:
            raise ScenarioError(f"randomization: {e}") from e
        self.cfg = cfg
        self.gen = SampleGenerator(prepare(cfg), sc.seed)
        g = self.gen
        rng = np.random.default_rng([sc.seed, 0x5CE7E])
        full = jitter_camera(g.setup.camera, cfg.camera_jitter, rng)  # the calibration error of this bag
        self.camera = g.stored_camera(full, g.ss)
        # keep the scene clear of the whole swept volume: the robot posed every 0.1 s
        ts = np.arange(0.0, sc.duration + 1e-9, 0.1)[:2000]
        pts = [self._robot_points(q)[::4] for q in motion.at(ts)]
        self._swept = np.concatenate(pts)
        self.scene = sample_scene(cfg, rng, self.camera, self._swept, g.renderer.robot_base_rgba,
                                  g.renderer.robot_geom_links, g.renderer.n_materials)
        overlap = max((sum(p.start <= o.start < p.end for p in sc.occlusions) for o in sc.occlusions), default=0)
        if len(self.scene.distractors) + overlap > g.renderer.max_distractors:  # keep slots for the occluders
            self.scene.distractors = self.scene.distractors[:g.renderer.max_distractors - overlap]
        # the image degradation of this camera: fixed blur and noise level (fresh noise per frame)
        nz, bl = cfg.noise, cfg.blur
        s_blur = rng.uniform(*bl.sigma) if bl.enabled and rng.uniform() < bl.prob else None
        s_noise = rng.uniform(*nz.sigma) if nz.enabled and rng.uniform() < nz.prob else None
        self.blur = BlurConfig(enabled=s_blur is not None, prob=1.0, sigma=[s_blur or 0.5, s_blur or 0.5])
        self.noise = NoiseConfig(enabled=s_noise is not None, prob=1.0, sigma=[s_noise or 1.0, s_noise or 1.0])
        grey = float(rng.uniform(0.2, 0.55))
        self._occ_rgba = [(grey, grey * rng.uniform(0.9, 1.1), grey * rng.uniform(0.9, 1.1), 1.0)
                          for _ in sc.occlusions]
        self._occ_fixed = {}
        self._replace = replace

    def close(self):
        self.gen.close()

    def _robot_points(self, q, T=None) -> np.ndarray:
        S = self.gen.samples
        T = self.gen.checker.link_frames(q) if T is None else T
        Ts = T[S.frame_index]
        return np.einsum("sij,sj->si", Ts[:, :3, :3], S.points) + Ts[:, :3, 3]

    def _target(self, name: str, T) -> np.ndarray:
        idx = self.gen.model.link_index
        if name == "wrist":
            return np.mean([T[idx[k]][:3, 3] for k in ("link_5", "link_6", "tool0")], axis=0) \
                + 0.04 * T[idx["tool0"]][:3, 2]
        return T[idx[name]][:3, 3]

    def occluders(self, t: float, T) -> list:
        from offline.sim.render import Distractor

        out = []
        cam = self.camera.T_base_camera[:3, 3]
        for k, o in enumerate(self.sc.occlusions):
            if not (o.start <= t < o.end):
                continue
            if o.follow or k not in self._occ_fixed:
                Tt = T if o.follow else self.gen.checker.link_frames(self.motion.at(o.start)[0])
                target = self._target(o.target, Tt)
                pts = self._robot_points(None, Tt)
                frac = o.position
                while True:  # move it towards the camera until it does not touch the arm
                    pos = cam + frac * (target - cam)
                    if np.min(np.linalg.norm(pts - pos, axis=1)) > o.size + 0.02 or frac <= 0.2:
                        break
                    frac -= 0.05
                if not o.follow:
                    self._occ_fixed[k] = pos
            else:
                pos = self._occ_fixed[k]
            out.append(Distractor("sphere", (o.size,), pos, np.eye(3), self._occ_rgba[k], -1, occluder=True))
        return out

    def render(self, index: int, t: float, q, want_visibility: bool = False):
        """(rgb (480, 640, 3) uint8, link visibility (7,) or None) of frame ``index`` at time ``t``."""
        import cv2

        from offline.sim.randomization import degrade_image
        from offline.sim.render import link_visibility

        g = self.gen
        q = np.asarray(q, float)
        T = g.checker.link_frames(q)
        occ = self.occluders(t, T)
        scene = self._replace(self.scene, distractors=list(self.scene.distractors) + occ) if occ else self.scene
        frame = g.renderer.render(q, self.camera, scene, link_frames=T)
        vis = link_visibility(g.samples, T, self.camera, frame.depth, frame.mask) if want_visibility else None
        rgb = frame.rgb
        if g.ss > 1:
            rgb = cv2.resize(rgb, (WIDTH, HEIGHT), interpolation=cv2.INTER_AREA)
        rgb = degrade_image(rgb, self.noise, self.blur, np.random.default_rng([self.sc.seed, 0xF4A, int(index)]))
        return np.ascontiguousarray(rgb), vis


_WORKER: dict = {}


def _init_worker(sc_source, motion_t, motion_q):
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        import cv2
        cv2.setNumThreads(1)
    except ImportError:  # pragma: no cover
        pass
    sc = load_scenario(sc_source)
    _WORKER["r"] = ScenarioRenderer(sc, Motion(motion_t, motion_q))


def _render_chunk(jobs):
    r = _WORKER["r"]
    return [(i,) + r.render(i, t, q, want) for i, t, q, want in jobs]


def _frames(sc: Scenario, motion: Motion, times: np.ndarray, want_vis: np.ndarray, workers: int):
    """Yields (index, rgb, visibility) in order."""
    q = motion.at(times)
    if sc.images == "blank":
        img = np.full((HEIGHT, WIDTH, 3), 96, np.uint8)
        for i in range(len(times)):
            yield i, img, None
        return
    jobs = [(i, float(times[i]), q[i], bool(want_vis[i])) for i in range(len(times))]
    if workers <= 1:
        r = ScenarioRenderer(sc, motion)
        try:
            for i, t, qi, want in jobs:
                yield (i,) + r.render(i, t, qi, want)
        finally:
            r.close()
        return
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    chunks = [jobs[k:k + 8] for k in range(0, len(jobs), 8)]
    with ctx.Pool(workers, initializer=_init_worker, initargs=(sc.source, motion.t, motion.q)) as pool:
        for res in pool.imap(_render_chunk, chunks):
            yield from res


# --------------------------------------------------------------------------------------
# the bag
# --------------------------------------------------------------------------------------
def render_frames(sc: Scenario, motion: Motion, times: np.ndarray, workers: int = 1):
    """Yields (index, rgb) of the scenario's frames at ``times`` in order (the bag's images, without a bag)."""
    for i, rgb, _vis in _frames(sc, motion, times, np.zeros(len(times), bool), workers):
        yield i, rgb


def _time(ts, ns: int):
    return ts.types["builtin_interfaces/msg/Time"](sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000)


def build_bag(sc: Scenario, out, *, storage: str | None = None, compression: str | None = None, workers: int = 1,
              overwrite: bool = False, progress: bool = True) -> dict:
    """Render ``sc`` into the bag folder ``out`` (written to ``out.partial`` and renamed when complete);
    returns the ground truth (also ``out/faults.json``)."""
    from armpose_ros.replay import open_writer, qos_profile, typestore

    storage = storage or sc.storage
    compression = compression or sc.compression
    out = Path(out)
    if out.exists():
        if not overwrite:
            raise FileExistsError(f"{out} exists: pass overwrite=True (--overwrite) or choose another path")
        shutil.rmtree(out)
    tmp_root = out.with_name(f".{out.name}.partial")  # rosbags names the storage file after the folder
    if tmp_root.exists():
        shutil.rmtree(tmp_root)
    tmp_root.mkdir(parents=True)
    tmp = tmp_root / out.name
    t_start = time.time()
    motion = make_motion(sc)
    enc = encoder_stream(sc, motion)
    img_t = sample_times(sc.image_rate, sc.duration)
    want_vis = np.zeros(len(img_t), bool)
    for o in sc.occlusions:  # measure what the occluder hides: during it and the second before
        want_vis |= (img_t >= o.start - 1.0) & (img_t < o.end)
    ts = typestore()
    T = ts.types
    Header, Image, JointState, String = (T["std_msgs/msg/Header"], T["sensor_msgs/msg/Image"],
                                         T["sensor_msgs/msg/JointState"], T["std_msgs/msg/String"])
    truth_msg = sc.ground_truth()
    sensor_qos = [qos_profile(reliable=True, depth=10)]
    try:
        w = open_writer(tmp, storage, compression)
    except ValueError as e:
        raise ScenarioError(str(e)) from e
    w.set_custom_data("armpose_scenario", sc.name)
    w.set_custom_data("armpose_scenario_hash", sc.hash())
    vis_rows: list[tuple[float, np.ndarray]] = []
    bar = _bar(len(img_t), progress, sc.name)
    with w:
        c_img = w.add_connection(sc.topics["image"], Image.__msgtype__, typestore=ts, offered_qos_profiles=sensor_qos)
        c_js = w.add_connection(sc.topics["joint_states"], JointState.__msgtype__, typestore=ts,
                                offered_qos_profiles=[qos_profile(depth=100)])
        c_gt = w.add_connection(sc.topics["ground_truth"], JointState.__msgtype__, typestore=ts,
                                offered_qos_profiles=[qos_profile(depth=100)])
        c_f = w.add_connection(sc.topics["faults"], String.__msgtype__, typestore=ts,
                               offered_qos_profiles=[qos_profile(transient_local=True, depth=1)])
        t0 = int(round(sc.start_time * 1e9))  # the time axis in integer ns: stamp = t0 + t
        ns = lambda t: t0 + int(round(t * 1e9))  # noqa: E731
        w.write(c_f, t0, ts.serialize_cdr(String(data=json.dumps(truth_msg)), String.__msgtype__))
        vel = motion.velocity(enc.t)
        js_lat, img_lat = int(round(sc.joint_latency_s * 1e9)), int(round(sc.image_latency_s * 1e9))
        k = 0  # next encoder sample

        def encoders_until(t_bag: float):
            nonlocal k
            while k < len(enc.t) and ns(enc.t[k]) + js_lat <= t_bag:
                stamp = ns(enc.t[k])
                hdr = Header(stamp=_time(ts, stamp), frame_id="")
                if enc.sent[k]:
                    idx = np.flatnonzero(enc.present[k])
                    m = JointState(header=hdr, name=[JOINTS[i] for i in idx], position=enc.q[k, idx].astype(float),
                                   velocity=np.zeros(0), effort=np.zeros(0))
                    w.write(c_js, stamp + js_lat, ts.serialize_cdr(m, JointState.__msgtype__))
                g = JointState(header=hdr, name=list(JOINTS), position=enc.truth[k].astype(float),
                               velocity=vel[k].astype(float), effort=np.zeros(0))
                w.write(c_gt, stamp + js_lat, ts.serialize_cdr(g, JointState.__msgtype__))
                k += 1

        for i, rgb, vis in _frames(sc, motion, img_t, want_vis, workers):
            stamp = ns(img_t[i])
            t_bag = stamp + img_lat
            encoders_until(t_bag)
            m = Image(header=Header(stamp=_time(ts, stamp), frame_id=sc.frame_id), height=HEIGHT, width=WIDTH,
                      encoding="rgb8", is_bigendian=0, step=WIDTH * 3, data=rgb.reshape(-1))
            w.write(c_img, t_bag, ts.serialize_cdr(m, Image.__msgtype__))
            if vis is not None:
                vis_rows.append((float(img_t[i]), vis))
            bar.update(1)
        encoders_until(math.inf)
    bar.close()
    for o, od in zip(sc.occlusions, truth_msg["occlusions"], strict=True):
        od["visibility"] = _visibility_summary(o, vis_rows)
    truth_msg["generated"] = {"seconds": round(time.time() - t_start, 2), "images": int(len(img_t)),
                              "joint_states": int(enc.sent.sum()), "storage": storage, "compression": compression,
                              "images_mode": sc.images}
    truth_msg["scenario_config"] = sc.source
    (tmp / "faults.json").write_text(json.dumps(truth_msg, indent=1, default=str))
    os.replace(tmp, out)
    tmp_root.rmdir()
    return truth_msg


def _visibility_summary(o: Occlusion, rows) -> dict | None:
    """Mean visibility of the links of the occluded joints (link_N for joint N) without (the second
    before) and with the occluder."""
    if not rows:
        return None
    t = np.array([r[0] for r in rows])
    v = np.stack([r[1] for r in rows])
    links = sorted(set(o.joints))  # visibility columns: base_link, link_1..6 -> joint N is column N
    before = v[(t >= o.start - 1.0) & (t < o.start)][:, links]
    during = v[(t >= o.start) & (t < o.end)][:, links]
    f = lambda a: [round(float(x), 4) for x in a.mean(0)] if len(a) else None  # noqa: E731
    return {"links": [f"link_{j}" for j in links], "before": f(before), "during": f(during)}


class _NoBar:
    def update(self, n):
        pass

    def close(self):
        pass


def _bar(total, enabled, name):
    if not enabled:
        return _NoBar()
    from tqdm import tqdm
    return tqdm(total=total, unit="img", desc=f"rendering {name}", dynamic_ncols=True, mininterval=1.0)


def read_ground_truth(bag) -> dict:
    """A scenario bag's ground truth: ``faults.json`` in its folder, else its ground-truth String topic."""
    from armpose_ros.replay import Bag, typestore

    bag = Path(bag)
    f = bag / "faults.json" if bag.is_dir() else bag.with_name("faults.json")
    if f.is_file():
        return json.loads(f.read_text())
    b = Bag(bag)
    ts = typestore()
    for t in b.info.topics.values():
        if t.msgtype == "std_msgs/msg/String":
            for m in b.messages([t.name]):
                try:
                    d = json.loads(ts.deserialize_cdr(m.data, m.msgtype).data)
                except (ValueError, TypeError):
                    continue
                if isinstance(d, dict) and d.get("format") == FORMAT:
                    return d
    raise FileNotFoundError(f"{bag}: no faults.json and no ground-truth topic: not a scenario bag")


TEST_BAGS = SOURCE_ROOT / "data" / "bags" / "test"


def cached_bag(name: str, cache: Path = TEST_BAGS) -> Path:
    """The rendered bag of config/scenarios/<name>.yaml, kept under ``cache`` by the scenario's hash (an older
    rendering of it is removed): what the tests replay."""
    sc = load_scenario(SOURCE_ROOT / "config" / "scenarios" / f"{name}.yaml")
    out = Path(cache) / f"{name}-{sc.hash()}"
    if not (out / "metadata.yaml").is_file():
        for old in Path(cache).glob(f"{name}-*"):
            shutil.rmtree(old, ignore_errors=True)
        build_bag(sc, out, progress=False, workers=1)
    return out


# --------------------------------------------------------------------------------------
# CLI
# --------------------------------------------------------------------------------------
# --- the long fault-detection run's plan (benchmarks/fault_detection.py, offline/bags/tune_monitor.py) ---
KINDS = ("offset", "drift", "stuck", "noise", "dropout")
DURATION = {"offset": 3.0, "drift": 5.0, "stuck": 4.0, "noise": 3.0, "dropout": 2.5}


def fault_list(rng: np.random.Generator, per_kind: int) -> list[dict]:
    """``per_kind`` faults of every kind, shuffled (joint, size, duration)."""
    faults = []
    offsets = [(j, s) for j in (1, 2, 3) for s in (5.0, 7.0, 10.0, 15.0)] + \
              [(j, s) for j in (4, 5) for s in (10.0, 15.0, 20.0)] + [(6, 25.0), (6, 40.0)]
    for k in range(per_kind):
        j, s = offsets[k % len(offsets)]
        faults.append({"kind": "offset", "joint": j, "size": float(s * rng.choice([-1, 1]))})
        faults.append({"kind": "drift", "joint": int(rng.integers(1, 6)),
                       "size": float(rng.uniform(2.0, 5.0) * rng.choice([-1, 1]))})
        faults.append({"kind": "stuck", "joint": int(rng.integers(1, 6))})
        faults.append({"kind": "noise", "joint": int(rng.integers(1, 7)), "size": float(rng.uniform(8.0, 20.0))})
        faults.append({"kind": "dropout"} if k % 2 == 0 else {"kind": "dropout", "joint": int(rng.integers(1, 7))})
    order = rng.permutation(len(faults))
    return [faults[i] for i in order]


# the faults an encoder cannot see in itself, which never jump: an offset present from a bag's first frame (a lost
# mastering) on each joint, at the smallest size the offset-recovery benchmark finds within 60 s of motion with
# probability 0.95 (benchmarks/results/offset_recovery.md, the shipped model: joint 4 from 45 deg), for LASTING_S;
# and a drift from zero at SLOW_DRIFT_DEG_S on each joint, from a bag's SLOW_DRIFT_START_S to its end
LASTING_DEG = (10.0, 5.0, 10.0, 45.0, 20.0, 20.0)
LASTING_S = 60.0
SLOW_DRIFT_DEG_S = 0.5
SLOW_DRIFT_START_S, SLOW_DRIFT_END_S = 5.0, 45.0


def never_jumping(seed: int) -> list[dict]:
    """One bag per joint with an offset from its first frame to its end, and one with a slow drift from zero."""
    rng = np.random.default_rng([seed, 0x1A57])
    bags = []
    for j, size in enumerate(LASTING_DEG, start=1):
        bags.append({"name": f"fd_{seed}_lasting_a{j}", "seed": seed * 1000 + 500 + j, "compression": "zstd",
                     "duration": LASTING_S, "trajectory": {"kind": "smooth", "speed_fraction": 0.25},
                     "faults": [{"kind": "offset", "joint": j, "start": 0.0, "end": LASTING_S,
                                 "size": float(size * rng.choice([-1, 1]))}], "occlusions": []})
    for j in range(1, 7):
        bags.append({"name": f"fd_{seed}_slowdrift_a{j}", "seed": seed * 1000 + 600 + j, "compression": "zstd",
                     "duration": SLOW_DRIFT_END_S, "trajectory": {"kind": "smooth", "speed_fraction": 0.25},
                     "faults": [{"kind": "drift", "joint": j, "start": SLOW_DRIFT_START_S, "end": SLOW_DRIFT_END_S,
                                 "size": float(SLOW_DRIFT_DEG_S * rng.choice([-1, 1]))}], "occlusions": []})
    return bags


def plan(seed: int, per_kind: int, healthy_min: float, bag_length: float, recovery_s: float = 3.0,
         warmup_s: float = 3.0, never_jump: bool = True) -> list[dict]:
    """Scenario dicts (offline.bags.scenario) for the whole run: bags of faults of every kind between healthy
    stretches, then (``never_jump``) the faults that never jump, :func:`never_jumping`."""
    rng = np.random.default_rng(seed)
    faults = fault_list(rng, per_kind)
    gap = max(5.0, healthy_min * 60.0 / len(faults) * 1.1)  # healthy seconds before each fault (10 % margin)
    bags, cur, t, k = [], None, 0.0, 0
    while k < len(faults) or cur is not None:
        if cur is None:
            n = len(bags)
            traj = {"kind": "pick_and_place"} if n % 4 == 3 else {"kind": "smooth", "speed_fraction": 0.25}
            cur = {"name": f"fd_{seed}_{n:02d}", "seed": seed * 1000 + n, "compression": "zstd",
                   "trajectory": traj, "faults": [], "occlusions": []}
            t = warmup_s
        if k >= len(faults):
            cur["duration"] = round(t + gap, 2)  # a healthy tail
            bags.append(cur)
            cur = None
            continue
        f = dict(faults[k])
        d = DURATION[f["kind"]]
        g = float(rng.uniform(0.8, 1.2) * gap)
        if t + g + d + recovery_s > bag_length and cur["faults"]:
            cur["duration"] = round(t + 1.0, 2)
            bags.append(cur)
            cur = None
            continue
        if len(cur["faults"]) % 3 == 1 and g > 4.0:  # an occluded wrist in the middle of some healthy stretches
            a = t + g / 2 - 1.0
            cur["occlusions"].append({"start": round(a, 2), "end": round(a + 2.0, 2), "target": "wrist"})
        f["start"] = round(t + g, 2)
        f["end"] = round(t + g + d, 2)
        cur["faults"].append(f)
        t = f["end"] + recovery_s
        k += 1
    return bags + (never_jumping(seed) if never_jump else [])


def main(argv=None) -> int:
    from offline.sim.datagen import parse_override

    ap = argparse.ArgumentParser(prog="python -m offline.bags.scenario", description=__doc__.split("\n\n")[0])
    ap.add_argument("scenario", help="scenario YAML (or the name of one in config/scenarios)")
    ap.add_argument("--out", required=True, help="bag folder to write")
    ap.add_argument("--storage", choices=("mcap", "sqlite3"), default=None, help="default: the scenario's (mcap)")
    ap.add_argument("--compression", choices=("none", "zstd"), default=None, help="mcap chunk compression")
    ap.add_argument("--workers", type=int, default=1, help="render processes")
    ap.add_argument("--set", action="append", default=[], type=parse_override, metavar="KEY=VALUE",
                    help="override a scenario value, e.g. --set duration=5 --set rates.image=10")
    ap.add_argument("--overwrite", action="store_true")
    ap.add_argument("--no-progress", action="store_true")
    a = ap.parse_args(argv)
    ov: dict = {}
    for o in a.set:
        ov = _merge(ov, o)
    try:
        sc = load_scenario(a.scenario, ov or None)
        gt = build_bag(sc, a.out, storage=a.storage, compression=a.compression, workers=a.workers,
                       overwrite=a.overwrite, progress=not a.no_progress)
    except (ScenarioError, FileExistsError, FileNotFoundError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    g = gt["generated"]
    size = sum(p.stat().st_size for p in Path(a.out).iterdir()) / 1e6
    print(f"wrote {a.out}: {g['images']} images, {g['joint_states']} joint_states, {len(gt['faults'])} faults, "
          f"{len(gt['occlusions'])} occlusions, {size:.1f} MB, {g['seconds']:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
