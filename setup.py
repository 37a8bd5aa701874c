import os
from glob import glob

from setuptools import find_packages, setup
from setuptools.command.install import install

package_name = "armpose_ros"


class InstallAndCompileKernels(install):
    """Install, then compile the pose fit's numba kernels in the installed copy: numba caches them in
    ``__pycache__`` beside the sources it compiled, keyed by their stamps, so a cache made in the source tree or the
    build folder is not the installed copy's, and the installed node would spend its first minute compiling.
    ``ARMPOSE_SKIP_KERNELS=1`` skips it; a failure is reported and the install stands (the node compiles them)."""

    def run(self):
        super().run()
        if os.environ.get("ARMPOSE_SKIP_KERNELS") == "1":
            return
        import subprocess
        import sys
        import tempfile

        lib = os.path.abspath(self.install_lib)
        code = ("import sys, armpose_ros, armpose_ros.fitting as f; "
                "assert armpose_ros.__file__.startswith(sys.argv[1]), armpose_ros.__file__; "
                "print(f'pose fit kernels compiled in the install ({f.warm_up(sys.argv[2]):.1f} s)')")
        env = {**os.environ, "PYTHONPATH": os.pathsep.join([lib, os.environ.get("PYTHONPATH", "")])}
        r = subprocess.run([sys.executable, "-c", code, lib, os.path.abspath("models/kr6r900sixx.json")],
                           cwd=tempfile.gettempdir(), env=env, capture_output=True, text=True)
        print(r.stdout.strip() if r.returncode == 0 else
              f"warning: the pose fit's kernels were not compiled in the install (the node will, at its first "
              f"start): {r.stderr.strip()[-500:]}")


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
    # the dashboard's page and its vendored chart library (armpose_ros/dashboard/static/vendor/uplot/VERSION)
    package_data={f"{package_name}.dashboard": ["static/*.*", "static/vendor/uplot/*"]},
    install_requires=["setuptools"],
    zip_safe=False,  # numba caches the compiled kernels beside the installed sources
    cmdclass={"install": InstallAndCompileKernels},
    maintainer="armpose_ros maintainers",
    maintainer_email="maintainers@armpose-ros.dev",
    description="Robot arm joint angles from one RGB camera, as an encoder-fault monitor (ROS 2).",
    license="Apache-2.0",
    tests_require=["pytest"],
    entry_points={"console_scripts": ["estimator = armpose_ros.ros.estimator_node:main",
                                    "replay = armpose_ros.ros.replay_node:main",
                                    "dashboard = armpose_ros.ros.dashboard_node:main"]},
)
