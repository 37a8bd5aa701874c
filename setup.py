from glob import glob

from setuptools import find_packages, setup

package_name = "armpose_ros"

setup(
    name=package_name,
    version="0.1.0",
    packages=find_packages(include=[package_name, f"{package_name}.*"]),
    data_files=[
        ("share/ament_index/resource_index/packages", [f"resource/{package_name}"]),
        (f"share/{package_name}", ["package.xml"]),
        (f"share/{package_name}/config", glob("config/*")),
        (f"share/{package_name}/models", glob("models/*")),
        (f"share/{package_name}/launch", glob("launch/*")),
    ],
    install_requires=["setuptools"],
    zip_safe=True,
    maintainer="armpose_ros maintainers",
    maintainer_email="maintainers@armpose-ros.dev",
    description="Robot arm joint angles from one RGB camera, as an encoder-fault monitor (ROS 2).",
    license="Apache-2.0",
    tests_require=["pytest"],
    entry_points={"console_scripts": ["estimator = armpose_ros.ros.estimator_node:main"]},
)
