import os

os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("LP_NUM_THREADS", "0")
os.environ.setdefault("ROS_PYTHON_CHECK_FIELDS", "1")

import numpy as np  # noqa: E402
import pytest  # noqa: E402


@pytest.fixture(scope="session")
def kr6_desc():
    from armpose_ros.description import load_description
    return load_description()


@pytest.fixture(scope="session")
def kr6_model(kr6_desc):
    return kr6_desc.model


@pytest.fixture(scope="session", params=["none", "gripper"])
def kr6_cloud(request):
    from training.robot_mesh import kr6
    return kr6(request.param)


@pytest.fixture
def rng():
    return np.random.default_rng(1234)
