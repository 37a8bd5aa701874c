"""The middleware profile for camera images between processes (no rclpy: call before ``rclpy.init``)."""
from __future__ import annotations

import os

from .paths import data_file

PROFILE_VARS = ("FASTRTPS_DEFAULT_PROFILES_FILE", "FASTDDS_DEFAULT_PROFILES_FILE")
FAST_DDS = ("rmw_fastrtps_cpp", "rmw_fastrtps_dynamic_cpp")


def use_package_dds_profile(environ=None) -> str | None:
    """Point Fast DDS at ``config/fastdds.xml`` (a 16 MB shared-memory segment, so a 640x480 image goes
    through shared memory instead of fragmented UDP) unless a profile is set already, the middleware is not
    Fast DDS or ``ARMPOSE_DDS_PROFILE=0``.  Must run before the process creates its first ROS context.
    Returns the profile set, or None."""
    env = os.environ if environ is None else environ
    if env.get("ARMPOSE_DDS_PROFILE", "1") == "0" or any(env.get(k) for k in PROFILE_VARS):
        return None
    if env.get("RMW_IMPLEMENTATION", FAST_DDS[0]) not in FAST_DDS:
        return None
    path = data_file("config", "fastdds.xml")
    if not path.is_file():
        return None
    env["FASTRTPS_DEFAULT_PROFILES_FILE"] = str(path)
    return str(path)
