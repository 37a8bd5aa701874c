"""The Fast DDS profile the executables use for 640x480 images between processes."""
import xml.etree.ElementTree as ET

from armpose_ros.dds import use_package_dds_profile
from armpose_ros.paths import data_file

NS = {"f": "http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles"}


def test_the_profile_gives_shared_memory_room_for_a_frame_and_keeps_udp():
    root = ET.parse(data_file("config", "fastdds.xml")).getroot()
    kinds = {d.find("f:transport_id", NS).text: d for d in root.iterfind(".//f:transport_descriptor", NS)}
    shm = [d for d in kinds.values() if d.find("f:type", NS).text == "SHM"]
    assert shm and int(shm[0].find("f:segment_size", NS).text) >= 4 * 640 * 480 * 3  # a few frames in flight
    assert any(d.find("f:type", NS).text == "UDPv4" for d in kinds.values())  # other machines still reach us
    part = root.find(".//f:participant", NS)
    assert part.get("is_default_profile") == "true"
    used = [t.text for t in part.iterfind(".//f:userTransports/f:transport_id", NS)]
    assert set(used) == set(kinds) and part.find(".//f:useBuiltinTransports", NS).text == "false"


def test_the_profile_is_set_only_when_nothing_else_is_chosen():
    env = {}
    path = use_package_dds_profile(env)
    assert path and env["FASTRTPS_DEFAULT_PROFILES_FILE"] == path and path.endswith("fastdds.xml")
    mine = {"FASTRTPS_DEFAULT_PROFILES_FILE": "/etc/my.xml"}
    assert use_package_dds_profile(mine) is None and mine == {"FASTRTPS_DEFAULT_PROFILES_FILE": "/etc/my.xml"}
    assert use_package_dds_profile({"FASTDDS_DEFAULT_PROFILES_FILE": "/etc/my.xml"}) is None
    for env in ({"RMW_IMPLEMENTATION": "rmw_cyclonedds_cpp"}, {"ARMPOSE_DDS_PROFILE": "0"}):
        assert use_package_dds_profile(env) is None and "FASTRTPS_DEFAULT_PROFILES_FILE" not in env
    assert use_package_dds_profile({"RMW_IMPLEMENTATION": "rmw_fastrtps_dynamic_cpp"})
