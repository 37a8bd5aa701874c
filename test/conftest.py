import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "0")
os.environ.setdefault("ROS_PYTHON_CHECK_FIELDS", "1")

import importlib.util  # noqa: E402
import inspect  # noqa: E402
import re  # noqa: E402
from pathlib import Path  # noqa: E402

import numpy as np  # noqa: E402
import pytest  # noqa: E402

# what only the offline requirements bring (requirements-train.txt): a test that imports it is marked ``offline``
OFFLINE_LIBS = "offline|torch|mujoco|trimesh|onnx|matplotlib|xacro|yourdfpy|rtbdata"
OFFLINE_IMPORT = re.compile(rf"^\s*(?:from|import)\s+(?:{OFFLINE_LIBS})\b", re.M)
OFFLINE_DIR = Path(__file__).resolve().parent / "offline"


def _have_offline() -> bool:
    try:
        return all(importlib.util.find_spec(m) is not None for m in ("torch", "mujoco", "trimesh"))
    except ImportError:
        return False


HAVE_OFFLINE = _have_offline()
# with the runtime's requirements alone, test/offline/ cannot even be imported: leave it out (and say so)
collect_ignore = [] if HAVE_OFFLINE else ["offline"]


def pytest_report_header(config):
    if not HAVE_OFFLINE:
        return "offline requirements missing: test/offline/ not collected; run with -m 'not offline'"


def needs_offline(func) -> bool:
    """The function's own source imports an offline module or library."""
    try:
        return bool(OFFLINE_IMPORT.search(inspect.getsource(func)))
    except (OSError, TypeError):
        return False


def pytest_collection_modifyitems(config, items):
    """Mark ``offline`` every test under test/offline/, and every other test that (or any of whose fixtures) imports
    offline code: ``pytest -m "not offline"`` then runs with the runtime's requirements alone."""
    for item in items:
        path = Path(str(item.fspath)).resolve()
        defs = getattr(getattr(item, "_fixtureinfo", None), "name2fixturedefs", {})
        if OFFLINE_DIR in path.parents or needs_offline(getattr(item, "function", None)) or any(
                needs_offline(d.func) for name in item.fixturenames for d in defs.get(name, ())):
            item.add_marker(pytest.mark.offline)


@pytest.fixture(scope="session")
def kr6_model():
    """The KR6's kinematics as the runtime has them: from the shipped model's metadata (no URDF tools needed; the
    metadata was written from the URDF, and test_kinematics checks both against the robot's facts)."""
    from armpose_ros.metadata import ModelMetadata
    from armpose_ros.paths import data_file
    return ModelMetadata.load(data_file("models", "kr6r900sixx.json")).robot


@pytest.fixture(scope="session", params=["none", "gripper"])
def kr6_cloud(request):
    from offline.sim.robot_mesh import kr6
    return kr6(request.param)


@pytest.fixture
def rng():
    return np.random.default_rng(1234)


@pytest.fixture(scope="session")
def ros_env():
    """An isolated DDS domain for this test run: random ROS_DOMAIN_ID, localhost-only discovery."""
    import random
    env = {"ROS_DOMAIN_ID": str(random.SystemRandom().randint(1, 100)),
           "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST", "ROS_PYTHON_CHECK_FIELDS": "1"}
    os.environ.update(env)
    return env


@pytest.fixture(scope="session")
def tiny_model(tmp_path_factory):
    """A tiny random-weight perspective generator exported with its metadata (a plumbing fixture only)."""
    import torch

    from armpose_ros.camera import CameraModel
    from armpose_ros.metadata import InputSpec
    from armpose_ros.paths import data_file
    from armpose_ros.preprocess import workspace_crop
    from armpose_ros.viewpoints import default_viewpoints, stack_T_V, to_viewpoints
    from offline.learn.export import build_metadata, export_onnx
    from offline.learn.network import NetConfig, PerspectiveGenerator
    from offline.sim.robot_mesh import kr6

    desc, tool, cloud = kr6("gripper")
    idx = np.arange(0, len(cloud.P_initial), 211)
    cfg = NetConfig(input_size=64, n_points=len(idx), widths=(8, 16, 16, 32), blocks=(1, 1, 1, 1), head_channels=8)
    torch.manual_seed(0)
    # random weights, outputs near the home cloud at each viewpoint (so the fit sees a sane scale)
    vps = default_viewpoints(4)
    mean = torch.from_numpy(to_viewpoints(cloud.P_initial[idx], stack_T_V(vps))).float()
    net = PerspectiveGenerator(cfg, mean, torch.full(mean.shape, 0.01))
    cam = CameraModel.from_yaml(data_file("config", "camera.yaml"))
    md = build_metadata("tiny", desc, tool, vps, cam, InputSpec(64, 64, workspace_crop(cam)),
                        cloud.P_initial[idx], cloud.labels[idx], idx)
    return export_onnx(net, md, tmp_path_factory.mktemp("tiny_model"))


@pytest.fixture(scope="session")
def colcon_install(tmp_path_factory):
    """``colcon build`` of a copy of the package (once per test run); returns the install folder."""
    import shutil
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parent.parent
    colcon = shutil.which("colcon", path=str(Path(sys.executable).parent))
    if colcon is None:
        pytest.fail("colcon is not installed in this environment (make setup installs it)")
    work = tmp_path_factory.mktemp("colcon")
    src = work / "src" / "armpose_ros"
    src.parent.mkdir()
    # a copy of the package without the virtual environment or caches
    skip = (".venv", ".git", "build", "install", "log", "__pycache__", "*.egg-info", ".pytest_cache", "data", "runs",
            "reports")
    shutil.copytree(root, src, ignore=shutil.ignore_patterns(*skip))
    r = subprocess.run([colcon, "build", "--base-paths", "src"], cwd=work, env=dict(os.environ),
                       capture_output=True, text=True, timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    return work / "install"


@pytest.fixture(scope="session")
def chromium():
    """Headless Chromium from the system packages (``make setup`` installs it with apt) driven by Playwright; the
    test is skipped, saying why, where either is missing (Playwright's own browser download is not used)."""
    import shutil

    exe = shutil.which("chromium") or shutil.which("chromium-browser")
    if exe is None:
        pytest.skip("chromium is not installed (apt-get install -y chromium, or make setup)")
    try:
        from playwright.sync_api import sync_playwright
    except ImportError:
        pytest.skip("playwright is not installed (pip install -r requirements-dev.txt, or make setup)")
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=exe, args=["--no-sandbox", "--disable-gpu"])
        try:
            yield browser
        finally:
            browser.close()
