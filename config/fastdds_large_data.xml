<?xml version="1.0" encoding="UTF-8" ?>
<!-- Fast DDS for camera frames between processes on one machine (docs/camera.md): shared memory
     big enough to carry a frame whole. Fast DDS's default segment holds 512 KiB, so a larger
     sample travels in 64 KiB fragments, and a best-effort (SensorData) subscriber such as the
     camera node loses every frame one fragment of which is lost: between two processes, most
     frames of a megabyte and more. Here a sample of up to 32 MiB is one shared-memory buffer,
     and UDP stays for discovery and other hosts. Give it to the camera driver and to the
     camera node (and anything else that takes the frames):
       export FASTRTPS_DEFAULT_PROFILES_FILE=$PWD/config/fastdds_large_data.xml -->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>polsun_shm_large</transport_id>
      <type>SHM</type>
      <segment_size>134217728</segment_size>
      <maxMessageSize>33554432</maxMessageSize>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>polsun_udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="polsun_large_data" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>polsun_shm_large</transport_id>
        <transport_id>polsun_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
