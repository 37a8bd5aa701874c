"""After ``colcon build``: the installed estimator starts with the installed params file, publishes
diagnostics, and exits cleanly on SIGINT; the params file and the launch file match the node."""
import ast
import os
import py_compile
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
import yaml

from armpose_ros.params import NODE_NAME, PARAMETERS

ROOT = Path(__file__).resolve().parent.parent


def test_params_file_matches_the_declared_parameters():
    d = yaml.safe_load((ROOT / "config" / "estimator.yaml").read_text())
    params = d[NODE_NAME]["ros__parameters"]
    assert set(params) == set(PARAMETERS)
    for name, value in params.items():
        default = PARAMETERS[name].default
        assert type(value) is type(default), f"{name}: {value!r} in the file, {default!r} declared"
        assert value == default, f"{name}: the file and the declared default disagree"


def test_launch_file_is_valid_launch_ros_code():
    path = ROOT / "launch" / "estimator.launch.py"
    py_compile.compile(str(path), doraise=True)
    tree = ast.parse(path.read_text())
    imports = {(n.module, a.name) for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) for a in n.names}
    assert ("launch_ros.actions", "Node") in imports and ("launch", "LaunchDescription") in imports
    assert any(isinstance(n, ast.FunctionDef) and n.name == "generate_launch_description" for n in tree.body)
    node = next(n for n in ast.walk(tree) if isinstance(n, ast.Call) and getattr(n.func, "id", "") == "Node")
    kw = {k.arg: k.value for k in node.keywords}
    assert ast.literal_eval(kw["package"]) == "armpose_ros"
    assert ast.literal_eval(kw["executable"]) == "estimator"
    assert ast.literal_eval(kw["name"]) == NODE_NAME
    assert "parameters" in kw and "remappings" in kw
    assert "estimator.yaml" in ast.unparse(tree)


def _installed_env(prefix: Path, ros_env: dict) -> dict:
    site = next((prefix / "lib").glob("python3*/site-packages"))
    env = dict(os.environ, **ros_env)
    env["AMENT_PREFIX_PATH"] = str(prefix)
    env["PYTHONPATH"] = os.pathsep.join([str(site)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    env["PYTHONUNBUFFERED"] = "1"
    return env


def test_installed_estimator_starts_publishes_diagnostics_and_exits_on_sigint(colcon_install, ros_env):
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
    from rclpy.executors import SingleThreadedExecutor

    prefix = colcon_install / "armpose_ros"
    exe = prefix / "lib" / "armpose_ros" / "estimator"  # where `ros2 run armpose_ros estimator` looks
    assert exe.is_file() and os.access(exe, os.X_OK)
    share = prefix / "share" / "armpose_ros"
    params = share / "config" / "estimator.yaml"
    assert params.is_file() and (share / "launch" / "estimator.launch.py").is_file()
    env = _installed_env(prefix, ros_env)
    # the ament index finds the installed package and its executable
    code = ("from ament_index_python.packages import get_package_prefix as g; import sys; print(g('armpose_ros'))")
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, timeout=30)
    assert r.returncode == 0 and Path(r.stdout.strip()) == prefix, r.stderr

    ctx = rclpy.Context()
    rclpy.init(context=ctx, domain_id=int(ros_env["ROS_DOMAIN_ID"]))
    listener = rclpy.create_node("installed_listener", context=ctx)
    got, ev = [], threading.Event()
    hwid = f"installed_test_{os.getpid()}"

    def on_diag(arr):
        if arr.status and arr.status[0].hardware_id == hwid:
            got.append(arr)
            ev.set()

    listener.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 10)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(listener)
    th = threading.Thread(target=ex.spin, daemon=True)
    th.start()
    proc = subprocess.Popen([str(exe), "--ros-args", "--params-file", str(params), "-p", f"hardware_id:={hwid}"],
                            env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        assert ev.wait(30), "no diagnostics from the installed node"
        arr = got[0]
        names = [s.name for s in arr.status]
        assert names == [f"{NODE_NAME}: joint_a{i}" for i in range(1, 7)] + [f"{NODE_NAME}: pipeline"]
        pipe = arr.status[-1]
        # no model is shipped yet: the node runs, reports ERROR and says why (share folder first)
        model = share / "models" / "kr6r900sixx.onnx"
        if model.is_file():
            assert pipe.level in (DiagnosticStatus.OK, DiagnosticStatus.STALE), pipe.message
        else:
            assert pipe.level == DiagnosticStatus.ERROR
            assert "model file not found" in pipe.message and str(model) in pipe.message
        assert proc.poll() is None, "the node exited on its own"
        # the install compiled the pose fit's kernels (setup.py): the node loads them, it does not spend its first
        # minute compiling (state "starting" while it warms up)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 20.0:
            v = {kv.key: kv.value for kv in got[-1].status[-1].values}
            if v.get("state") != "starting":
                break
            time.sleep(0.2)
        assert v.get("state") != "starting", f"still starting after 20 s: {got[-1].status[-1].message}"
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=15)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        ex.shutdown()
        th.join(timeout=5)
        listener.destroy_node()
        rclpy.shutdown(context=ctx)
    assert proc.returncode == 0, out
    assert "Traceback" not in out, out


@pytest.mark.parametrize("params_file", ["config/estimator.yaml"])
def test_source_tree_node_module_runs_main(params_file, ros_env):
    """The entry point works from the source tree too (python -m), and SIGINT is a clean exit."""
    env = dict(os.environ, **ros_env, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "armpose_ros.ros.estimator_node", "--ros-args", "--params-file",
                             str(ROOT / params_file), "-p", "hardware_id:=source_tree_test"],
                            cwd=ROOT, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    try:
        deadline = time.monotonic() + 20
        lines = []
        while time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line:
                break
            lines.append(line)
            if "armpose_estimator" in line:  # its first log line: started
                break
        assert proc.poll() is None, "".join(lines)
        proc.send_signal(signal.SIGINT)
        out, _ = proc.communicate(timeout=15)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 0, "".join(lines) + out
    assert "Traceback" not in out


KERNEL_CHECK = "import armpose_ros; print(armpose_ros.__file__)"


def test_the_readme_ros_section_as_written(colcon_install, ros_env, tmp_path):
    """The README's ROS section, line by line: after ``colcon build``, ``source install/setup.bash`` works, the
    installed package is the one imported, and the installed replay
    executable plays a bag with ``--remap /camera/image_raw:=/image``."""
    from test_replay_cli import replay_command, tiny_bag

    readme = (ROOT / "README.md").read_text()
    section = readme.split("## In a ROS 2 workspace", 1)[1].split("\n## ", 1)[0]
    assert "source install/setup.bash" in section and "colcon build" in section
    assert "replay BAG --remap /camera/image_raw:=/image" in section
    setup = colcon_install / "setup.bash"
    assert setup.is_file(), "colcon-bash is not installed: no install/setup.bash"
    prefix = colcon_install / "armpose_ros"
    env = dict(os.environ, **ros_env, PYTHONUNBUFFERED="1")
    env.pop("AMENT_PREFIX_PATH", None)
    r = subprocess.run(["bash", "-c", f"source {setup} && {sys.executable} -c '{KERNEL_CHECK}'"], env=env,
                       capture_output=True, text=True, timeout=120, cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    path = r.stdout.split()[-1]
    assert Path(path).is_relative_to(prefix), path  # the installed package, not the source tree's
    bag = tiny_bag(tmp_path / "bag")
    exe = ["bash", "-c", f'source {setup} && exec {prefix}/lib/armpose_ros/replay "$@"', "replay"]
    rc, out, count = replay_command(exe, bag, env)
    assert rc == 0 and count == 10, out
