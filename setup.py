import os
from glob import glob

from setuptools import find_packages, setup

package_name = "armpose_ros"


def files(pattern: str) -> list[str]:
    """Plain files only: a folder (e.g. a stray __pycache__) in data_files breaks the install."""
    return [f for f in sorted(glob(pattern)) if os.path.isfile(f)]


setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(include=[package_name, f"{package_name}.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{package_name}"]),
        (f"share/{package_name}", ["package.xml"]),
        (f"share/{package_name}/config", files("config/*")),
        (f"share/{package_name}/config/scenarios", files("config/scenarios/*.yaml")),
        (f"share/{package_name}/models", files("models/*")),
        (f"share/{package_name}/launch", files("launch/*.py")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="armpose_ros maintainers",
    maintainer_email="maintainers@armpose-ros.dev",
    description="Robot arm joint angles from one RGB camera, as an encoder-fault monitor (ROS 2).",
    license="Apache-2.0",
    tests_require=["pytest"],
    entry_points={"console_scripts": ["estimator = armpose_ros.ros.estimator_node:main",
                                    "replay = armpose_ros.ros.replay_node:main"]},
)
