<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS profile for armpose_ros (the default middleware of ROS 2 Jazzy).

     A 640x480 rgb8 image (921,600 bytes) does not fit Fast DDS's default 512 KB shared-memory
     segment, so between processes on one machine it goes through fragmented UDP: 13.8 ms p50 and
     about 10 % of the frames lost at 30 Hz on this machine, and the loss grew to half the frames for
     minutes at a time in the 30-minute soak. With a 16 MB segment the same transfer takes 3.1 ms
     p50. UDPv4 stays on for other machines (RViz, Foxglove).

     The estimator and replay executables use this file when no profile is set
     (FASTRTPS_DEFAULT_PROFILES_FILE / FASTDDS_DEFAULT_PROFILES_FILE) and the middleware is Fast DDS;
     set ARMPOSE_DDS_PROFILE=0 to keep Fast DDS's defaults. The camera driver publishing the images
     needs it too: FASTRTPS_DEFAULT_PROFILES_FILE=<share>/armpose_ros/config/fastdds.xml -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>shm_16mb</transport_id>
      <type>SHM</type>
      <segment_size>16777216</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="armpose_ros_default" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>shm_16mb</transport_id>
        <transport_id>udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
