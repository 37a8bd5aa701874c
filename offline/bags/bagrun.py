"""Replay a scenario bag through the estimator node and record what it says.

Used by ``make demo`` (:mod:`offline.bags.demo`), the bag integration tests and the fault-detection
and soak benchmarks.  One :class:`Session` is an isolated ROS context (its own domain id when
asked) holding

* the estimator node, in this process (:class:`~armpose_ros.ros.estimator_node.EstimatorNode`
  on its own executor thread) or as a child process (``python -m offline.bags.bagrun node ...``,
  so that its memory can be measured and it does not share the GIL with the replay);
* a driver node with the :class:`~armpose_ros.ros.replay_node.Replayer` (raw CDR, recorded
  timing) and a :class:`~armpose_ros.ros.replay_node.BagRecorder` of the node's outputs
  (``/armpose_estimator/joint_states`` and ``/diagnostics``), time-stamped on the replayed
  bag's time axis, so that scoring compares like with like at any replay rate.

The estimator is the shipped model (``estimator="model"``) or :class:`OracleEstimator`, a
test double that returns the bag's true joint angles (with a little noise) and a low
confidence for the joints an occlusion hides: it checks the harness, never the model.
"""
from __future__ import annotations

import argparse
import functools
import hashlib
import json
import os
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from armpose_ros.paths import SOURCE_ROOT, data_file
from offline.bags.score import read_joint_states

NODE = "armpose_estimator"
ESTIMATE_TOPIC = f"/{NODE}/joint_states"


class SessionError(RuntimeError):
    pass


# --------------------------------------------------------------------------------------
# ground truth and the oracle
# --------------------------------------------------------------------------------------
class OracleEstimator:
    """Test double of the estimator core: the bag's true angles at each image stamp (plus gaussian
    noise of ``noise_deg``), confidence 0.95, and ``occluded_confidence`` for the joints of an
    occlusion event while it lasts."""

    model_name = "oracle"

    def __init__(self, bag, noise_deg: float = 0.3, seed: int = 0, occluded_confidence: float = 0.01):
        from armpose_ros.camera import CameraModel
        from offline.bags.scenario import read_ground_truth
        from offline.sim.description import load_description

        self.robot = load_description().model
        self.camera = CameraModel.from_yaml(data_file("config", "camera.yaml"))
        self.joint_names = list(self.robot.joint_names)
        gt = read_ground_truth(bag)
        self.t, self.q = read_joint_states(bag, gt["topics"]["ground_truth"])
        self.occlusions = [(o["start_stamp"], o["end_stamp"], [j - 1 for j in o["joints"]]) for o in gt["occlusions"]]
        from armpose_ros.replay import Bag, image_period_ns

        info = Bag(bag).info  # a looped replay shifts the stamps by what the Replayer's loop period is
        self.period = ((info.end_ns - info.start_ns) + image_period_ns(info)) * 1e-9
        self.t0 = info.start_ns * 1e-9
        self.noise = np.radians(noise_deg)
        self.occluded_confidence = occluded_confidence
        self.rng = np.random.default_rng(seed)

    def estimate(self, image_rgb, stamp=None):
        from armpose_ros.estimator import Estimate

        s = float(stamp)
        if self.t.size and s > self.t[-1] + 0.5:  # a looped replay with shifted stamps
            s = self.t0 + (s - self.t0) % self.period
        q = np.array([np.interp(s, self.t, self.q[:, j]) for j in range(6)]) + self.rng.normal(0, self.noise, 6)
        conf = np.full(6, 0.95)
        for a, b, joints in self.occlusions:
            if a <= s < b:
                conf[joints] = self.occluded_confidence
        return Estimate(q=q, confidence=conf, kept=np.ones(4, bool), points=np.zeros((4, 3)), stamp=stamp,
                        timings={"preprocess": 0.0, "onnx": 0.0, "fovea": 0.0, "fit": 0.0})


def shipped_model() -> Path:
    return data_file("models", "kr6r900sixx.onnx")


def model_fingerprint(model) -> str:
    """sha256 over a model's files: the ONNX, its metadata and the fovea the metadata names.  Shipping a new model
    keeps the path, so what was made with the old files (a replay, cached estimates) is known stale by this."""
    model = Path(model)
    meta = model.with_suffix(".json")
    files = [model, meta]
    try:
        fovea = (json.loads(meta.read_text()).get("fovea") or {}).get("file")
    except (OSError, ValueError):
        fovea = None
    if fovea:
        files.append(model.parent / fovea)
    return _files_sha256(tuple((str(f), *_stat_key(f)) for f in files))


def _stat_key(f: Path) -> tuple[int, int]:
    try:
        st = f.stat()
        return st.st_size, st.st_mtime_ns
    except OSError:
        return -1, -1


@functools.lru_cache(maxsize=16)
def _files_sha256(files: tuple) -> str:
    """Hash of the files (path, size, mtime) names, read once per version: a benchmark asks for every bag."""
    h = hashlib.sha256()
    for name, size, _mtime in files:
        f = Path(name)
        h.update(f.name.encode())
        h.update(f.read_bytes() if size >= 0 and f.is_file() else b"<missing>")
    return h.hexdigest()


def replay_fingerprint(estimator: str, model, params: dict) -> str:
    """What decides a replay's outcome besides the bag: the estimator, the model's files, the camera config and the
    node's parameters (its defaults with ``params`` over them; the per-session ``hardware_id`` left out)."""
    from armpose_ros.params import defaults

    effective = defaults() | dict(params)
    effective.pop("hardware_id", None)
    d = {"estimator": estimator, "model": model_fingerprint(model) if estimator == "model" else None,
         "camera": hashlib.sha256(data_file("config", "camera.yaml").read_bytes()).hexdigest(), "params": effective}
    return hashlib.sha256(json.dumps(d, sort_keys=True, default=str).encode()).hexdigest()


def stale_recording(recording) -> str | None:
    """None when ``recording`` (a Session's folder) was made with the model files, camera config and node parameter
    defaults there are now; else why it is stale."""
    f = Path(recording) / "session.json"
    if not f.is_file():
        return "no session.json"
    s = json.loads(f.read_text())
    if "fingerprint" not in s:
        return "recorded before recordings carried a fingerprint of the model and settings"
    if replay_fingerprint(s.get("estimator"), s.get("model_path"), s.get("params", {})) != s["fingerprint"]:
        return "recorded with another model, camera config or node parameter defaults"
    return None


# the parameters a Session sets itself (besides those it is given)
SESSION_PARAMS = ("hardware_id", "publish_debug_image", "publish_points", "model_path", "use_sim_time")


def recorded_otherwise(recording, estimator: str, model, params: dict, in_process: bool) -> str | None:
    """None when ``recording`` was made with this estimator, model path, node parameters and node placement."""
    s = json.loads((Path(recording) / "session.json").read_text())
    if s.get("estimator") != estimator:
        return f"estimator {s.get('estimator')}, not {estimator}"
    if estimator == "model" and Path(s.get("model_path") or "") != Path(model):
        return f"model {s.get('model_path')}, not {model}"
    then = {k: v for k, v in s.get("params", {}).items() if k not in SESSION_PARAMS}
    now = {k: v for k, v in params.items() if k not in SESSION_PARAMS}
    changed = sorted(k for k in set(then) | set(now) if then.get(k) != now.get(k))
    if changed:
        return "other node parameters: " + ", ".join(changed)
    if bool(s.get("in_process")) != bool(in_process):
        return "the node " + ("in-process" if s.get("in_process") else "a child process") + " then"
    return None


def benchmark_model_and_out(estimator: str, model, out, results: Path) -> tuple[Path, Path]:
    """The model a benchmark runs and where its results go; exits with a clear message when the
    shipped-results folder would get another estimator's figures or the model file is missing."""
    import sys

    shipped = estimator == "model" and model is None
    out = Path(out) if out else results
    if not shipped and out.resolve() == results.resolve():
        sys.exit(f"{results.parent.name}/{results.name} is for the shipped model only: "
                 "pass --out for another estimator or model")
    model = Path(model) if model else shipped_model()
    if estimator == "model" and not model.is_file():
        sys.exit(f"model {model} not found")
    return model, out


def make_estimator(kind, bag=None, model_path=None):
    """None (the node loads ``model_path`` / the shipped model itself), an :class:`OracleEstimator`,
    or the object given."""
    if kind == "model":
        return None
    if kind == "oracle":
        return OracleEstimator(bag)
    return kind


# --------------------------------------------------------------------------------------
# the session
# --------------------------------------------------------------------------------------
@dataclass
class SessionResult:
    recording: Path
    published: dict = field(default_factory=dict)
    recorded: dict = field(default_factory=dict)
    wall_s: float = 0.0
    max_lateness_s: float = 0.0
    node_counts: dict = field(default_factory=dict)
    hardware_id: str = ""


_count = 0


def _param_arg(v) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, (list, tuple)):
        return "[" + ",".join(_param_arg(x) for x in v) + "]"
    return str(v)


class Session:
    """``with Session(bag, recording) as s: s.play()`` -- see the module docstring."""

    def __init__(self, bag, recording=None, *, estimator="model", model_path=None, params: dict | None = None,
                 in_process: bool = True, use_sim_time: bool = False, domain_id: int | None = None,
                 rate: float = 1.0, start_offset: float = 0.0, loop: bool = False, shift_stamps: bool = False,
                 on_diagnostics=None, node_start_timeout: float = 120.0, record_storage: str = "mcap"):
        global _count
        from offline.bags.scenario import read_ground_truth

        _count += 1
        self.bag = Path(bag)
        self.gt = read_ground_truth(self.bag)
        self.recording = Path(recording) if recording is not None else None
        self.kind = estimator if isinstance(estimator, str) else "object"
        self.estimator = estimator
        self.model_path = model_path
        self.hardware_id = f"armpose_bagrun_{os.getpid()}_{_count}"
        self.params = {"hardware_id": self.hardware_id, "publish_debug_image": False, "publish_points": False,
                       **(params or {})}
        if model_path:
            self.params["model_path"] = str(model_path)
        if use_sim_time:
            self.params["use_sim_time"] = True
        self.in_process = in_process
        self.use_sim_time = use_sim_time
        self.domain_id = domain_id
        self.rate, self.start_offset, self.loop, self.shift_stamps = rate, start_offset, loop, shift_stamps
        self.on_diagnostics = on_diagnostics
        self.node_start_timeout = node_start_timeout
        self.record_storage = record_storage
        self.latest_diag = None
        self.diag_count = 0
        self.proc: subprocess.Popen | None = None
        self.node = None
        self._threads: list[threading.Thread] = []
        self._executors = []
        self._ready = threading.Event()

    # --- set-up ------------------------------------------------------------------------------
    def __enter__(self):
        try:
            self._start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc):
        self.close()
        return False

    def _spin(self, node, name):
        from rclpy.executors import ExternalShutdownException, SingleThreadedExecutor

        ex = SingleThreadedExecutor(context=self.ctx)
        ex.add_node(node)
        self._executors.append(ex)

        def run():
            try:
                ex.spin()
            except (ExternalShutdownException, Exception):
                pass
        th = threading.Thread(target=run, name=name, daemon=True)
        th.start()
        self._threads.append(th)

    def _start(self):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import JointState

        from armpose_ros.ros.replay_node import BagRecorder, Replayer

        topics = self.gt["topics"]
        self.ctx = rclpy.Context()
        kw = {} if self.domain_id is None else {"domain_id": int(self.domain_id)}
        rclpy.init(context=self.ctx, **kw)
        self.driver = rclpy.create_node("armpose_bagrun", context=self.ctx)
        self.replayer = Replayer(self.driver, self.bag, rate=self.rate, start_offset=self.start_offset,
                                 topics=[topics["image"], topics["joint_states"]], clock=self.use_sim_time,
                                 loop=self.loop, shift_stamps=self.shift_stamps)
        if self.use_sim_time:
            self.replayer.start_clock(preroll_s=self.node_start_timeout + 30.0)  # the node's timers run on it
        self.driver.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 50)
        self.recorder = None
        if self.recording is not None:
            if self.recording.exists():
                import shutil
                shutil.rmtree(self.recording)
            self.recorder = BagRecorder(self.driver, self.recording,
                                        {ESTIMATE_TOPIC: JointState, "/diagnostics": DiagnosticArray},
                                        storage=self.record_storage, clock_ns=self.replayer.bag_now_ns)
        self._spin(self.driver, "bagrun_driver")
        remaps = {"image": topics["image"], "joint_states": topics["joint_states"]}
        if self.in_process:
            from rclpy.parameter import Parameter

            from armpose_ros.ros.estimator_node import EstimatorNode

            est = make_estimator(self.estimator, self.bag, self.model_path)
            cli = ["--ros-args"] + [a for k, v in remaps.items() for a in ("-r", f"{k}:={v}")]
            self.node = EstimatorNode(est, context=self.ctx, cli_args=cli,
                                      parameter_overrides=[Parameter(k, value=v) for k, v in self.params.items()])
            if self.node.setup_error:
                raise SessionError(f"the estimator node is not running: {self.node.setup_error}")
            if self.recording is not None:
                self.node.monitor_inputs = []  # saved beside the recording (offline.bags.remonitor)
            self._spin(self.node, "bagrun_estimator")
        else:
            self._start_process(remaps)
        self._wait_ready()

    def _start_process(self, remaps):
        if self.kind not in ("model", "oracle"):
            raise SessionError("a child-process node needs estimator 'model' or 'oracle'")
        cmd = [sys.executable, "-m", "offline.bags.bagrun", "node", "--estimator", self.kind, "--bag", str(self.bag),
               "--ros-args"]
        for k, v in remaps.items():
            cmd += ["-r", f"{k}:={v}"]
        for k, v in self.params.items():
            cmd += ["-p", f"{k}:={_param_arg(v)}"]
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        if self.domain_id is not None:
            env["ROS_DOMAIN_ID"] = str(self.domain_id)
        env["PYTHONPATH"] = os.pathsep.join([str(SOURCE_ROOT)] + [p for p in env.get("PYTHONPATH", "").split(
            os.pathsep) if p])
        self.proc = subprocess.Popen(cmd, cwd=str(SOURCE_ROOT), env=env, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT, text=True)
        self._log: list[str] = []

        def pump():
            for line in self.proc.stdout:
                self._log.append(line.rstrip())
                del self._log[:-200]
        th = threading.Thread(target=pump, name="bagrun_node_log", daemon=True)
        th.start()
        self._threads.append(th)

    @property
    def node_pid(self) -> int:
        return self.proc.pid if self.proc is not None else os.getpid()

    def node_log(self) -> str:
        return "\n".join(getattr(self, "_log", []))

    def _on_diag(self, arr):
        if not arr.status or arr.status[0].hardware_id != self.hardware_id:
            return
        self.latest_diag = arr
        self.diag_count += 1
        self._ready.set()
        if self.on_diagnostics is not None:
            self.on_diagnostics(arr)

    def _wait_ready(self):
        end = time.monotonic() + self.node_start_timeout
        while time.monotonic() < end:
            if self.proc is not None and self.proc.poll() is not None:
                raise SessionError(f"the estimator node exited with status {self.proc.returncode}:\n{self.node_log()}")
            if self._ready.is_set():
                pipe = next((s for s in self.latest_diag.status if s.name.endswith(": pipeline")), None)
                if pipe is not None and _value(pipe, "state") == "not_estimating":
                    raise SessionError(f"the estimator node is not running: {pipe.message}")
                matched = (self.replayer.wait_for_subscribers(timeout=0.0) and self.replayer.wait_for_subscribers(
                    [self.gt["topics"]["joint_states"]], timeout=0.0))
                if matched and (self.recorder is None or self.recorder.publisher_count() > 0):
                    return
            time.sleep(0.05)
        raise SessionError(f"the estimator node did not come up within {self.node_start_timeout:.0f} s"
                           + (f":\n{self.node_log()}" if self.proc is not None else ""))

    # --- playing -----------------------------------------------------------------------------
    def play(self, duration_s: float | None = None, settle_s: float = 1.5) -> SessionResult:
        """Replay (blocking), then keep listening ``settle_s`` so the last diagnostics are recorded."""
        st = self.replayer.play(duration_s)
        time.sleep(settle_s)
        res = SessionResult(self.recording, dict(st.published), {}, st.wall_s, st.max_lateness_s,
                            dict(self.node.counts) if self.node is not None else self._counts_from_diag(),
                            self.hardware_id)
        if self.recorder is not None:
            self.recorder.close()
            res.recorded = dict(self.recorder.counts)
            self._write_session_json(res)
            if self.node is not None and self.node.monitor_inputs is not None:
                from offline.bags.remonitor import MONITOR_INPUTS, save_inputs

                save_inputs(self.recording / MONITOR_INPUTS, self.node)
        return res

    def _counts_from_diag(self) -> dict:
        if self.latest_diag is None:
            return {}
        pipe = next((s for s in self.latest_diag.status if s.name.endswith(": pipeline")), None)
        v = {kv.key: kv.value for kv in pipe.values} if pipe is not None else {}
        keys = {"processed": "frames processed", "dropped": "frames dropped (busy)", "lost": "frames lost in transport",
                "images_rejected": "images rejected", "not_compared": "frames not compared"}
        return {k: int(v[n]) for k, n in keys.items() if n in v and v[n].lstrip("-").isdigit()}

    def _write_session_json(self, res: SessionResult):
        d = {"bag": str(self.bag), "scenario": self.gt.get("scenario"), "hardware_id": self.hardware_id,
             "estimator": self.kind, "model_path": str(self.model_path or shipped_model()) if self.kind == "model"
             else None, "rate": self.rate, "start_offset": self.start_offset, "use_sim_time": self.use_sim_time,
             "in_process": self.in_process, "published": res.published, "recorded": res.recorded,
             "wall_s": round(res.wall_s, 3), "max_lateness_s": round(res.max_lateness_s, 4),
             "node_counts": res.node_counts, "params": {k: v for k, v in self.params.items()}}
        d["fingerprint"] = replay_fingerprint(self.kind, d["model_path"], d["params"])
        (self.recording / "session.json").write_text(json.dumps(d, indent=1, default=str))

    # --- tear-down ----------------------------------------------------------------------------
    def close(self):
        import rclpy

        rep = getattr(self, "replayer", None)
        if rep is not None:
            rep.stop()
        rec = getattr(self, "recorder", None)
        if rec is not None:
            rec.close()
        if self.proc is not None:
            interrupt(self.proc)
        for ex in self._executors:
            ex.shutdown(timeout_sec=2.0)
        for th in self._threads:
            th.join(timeout=5.0)
        if self.node is not None:
            self.node.destroy_node()
            self.node = None
        if rep is not None:
            rep.close()
            self.replayer = None
        if getattr(self, "driver", None) is not None:
            self.driver.destroy_node()
            self.driver = None
        if getattr(self, "ctx", None) is not None:
            rclpy.try_shutdown(context=self.ctx)
            self.ctx = None


def _value(status, key: str) -> str | None:
    """A diagnostic status's value for ``key`` (None when it has none)."""
    return next((kv.value for kv in status.values if kv.key == key), None)


def run_session(bag, recording, **kw) -> SessionResult:
    play_kw = {k: kw.pop(k) for k in ("duration_s", "settle_s") if k in kw}
    with Session(bag, recording, **kw) as s:
        return s.play(**play_kw)


# --------------------------------------------------------------------------------------
# the child-process node
# --------------------------------------------------------------------------------------
def node_main(argv) -> int:
    import rclpy
    from rclpy.utilities import remove_ros_args

    from armpose_ros.dds import use_package_dds_profile
    from armpose_ros.ros.estimator_node import EstimatorNode, spin

    ap = argparse.ArgumentParser(prog="python -m offline.bags.bagrun node")
    ap.add_argument("--estimator", choices=("model", "oracle"), default="model")
    ap.add_argument("--bag", default=None, help="the bag (the oracle reads its ground truth)")
    a = ap.parse_args(remove_ros_args(["x"] + list(argv))[1:])
    use_package_dds_profile()
    rclpy.init(args=["x"] + list(argv))
    parent = os.getppid()

    def orphaned():  # the session that started us is gone: stop (no node outlives its session)
        while rclpy.ok():
            if os.getppid() != parent:
                rclpy.try_shutdown()
                return
            time.sleep(1.0)
    threading.Thread(target=orphaned, daemon=True).start()
    spin(lambda: EstimatorNode(make_estimator(a.estimator, a.bag)))
    return 0


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] == "node":
        return node_main(argv[1:])
    print("usage: python -m offline.bags.bagrun node --estimator model|oracle --bag BAG --ros-args ...",
          file=sys.stderr)
    return 2


if __name__ == "__main__":
    sys.exit(main())


def interrupt(proc: subprocess.Popen, timeout: float = 10.0) -> int | None:
    """Stop a child node as Ctrl-C would (SIGINT: it shuts down cleanly), killing it after ``timeout`` s."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(timeout=5)
    return proc.returncode
