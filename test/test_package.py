"""The ament_python layout: package.xml validates, colcon builds, the ament index finds it."""
import os
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_package_xml_validates():
    from catkin_pkg.package import parse_package

    pkg = parse_package(str(ROOT / "package.xml"))  # raises InvalidPackage on a bad manifest
    pkg.validate()
    assert pkg.name == "armpose_ros" and pkg.package_format == 3
    deps = {d.name for d in pkg.exec_depends}
    assert {"rclpy", "sensor_msgs", "diagnostic_msgs", "std_msgs"} <= deps
    assert "python3-pytest" in {d.name for d in pkg.test_depends}
    assert pkg.get_build_type() == "ament_python"


def test_colcon_build_installs_share_and_index(colcon_install):
    prefix = colcon_install / "armpose_ros"
    share = prefix / "share" / "armpose_ros"
    assert (share / "package.xml").is_file()
    assert (share / "config" / "camera.yaml").is_file()
    assert (prefix / "share" / "ament_index" / "resource_index" / "packages" / "armpose_ros").is_file()
    # the runtime alone is installed: the offline tools and the tests stay in the source tree
    site = list(prefix.glob("lib/python3*/site-packages"))
    assert site and (site[0] / "armpose_ros" / "params.py").is_file()
    assert not (site[0] / "offline").exists() and not (site[0] / "test").exists()
    code = ("from ament_index_python.packages import get_package_share_directory as g, get_packages_with_prefixes as p;"
            "import sys; print(g('armpose_ros')); assert 'armpose_ros' in p()")
    env = dict(os.environ, AMENT_PREFIX_PATH=str(prefix))
    r = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert Path(r.stdout.strip()) == share
