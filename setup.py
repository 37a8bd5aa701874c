import os
import subprocess
import sys
from glob import glob

from setuptools import find_packages, setup
from setuptools.command.build_py import build_py

package_name = "armpose_ros"


def files(pattern: str) -> list[str]:
    """Plain files only: a folder (e.g. a stray __pycache__) in data_files breaks the install."""
    return [f for f in sorted(glob(pattern)) if os.path.isfile(f)]


class BuildWithKernels(build_py):
    """Compile the pose fit's numba kernels once into the built package, so that the installed node loads them
    instead of compiling them on its first start (about a minute).  Compiled here, not copied from the source
    tree's cache: the install copies files with whole-second times, and numba's index checks the source's time."""

    def run(self):
        super().run()
        if getattr(self, "editable_mode", False) or os.environ.get("ARMPOSE_SKIP_KERNELS") == "1":
            return
        print("compiling the pose fit's kernels once (numba, about a minute)", flush=True)
        r = subprocess.run([sys.executable, "-m", f"{package_name}.fitting"], cwd=self.build_lib)
        if r.returncode:
            print("warning: the kernels were not compiled; the node compiles them on its first start")


setup(
    name=package_name,
    cmdclass={"build_py": BuildWithKernels},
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
