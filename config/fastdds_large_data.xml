<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS (2.14, rmw_fastrtps_cpp 8.4 on ROS 2 Jazzy) profile for large messages such as
  LiDAR PointCloud2 (a 107k-point Ouster OS-1-128 scan is 1.7 MB).

  Why: with Fast DDS's defaults, processes on one machine talk over a 512 KB shared-memory
  segment, so a 1.7 MB sample goes in many fragments; a best-effort (sensor-data) reader loses
  the whole sample when any fragment is dropped, and from a reliable publisher in another
  process it got 1 scan in 20. With a 16 MB segment every scan fits whole: 20 of 20.

  Use: export FASTDDS_DEFAULT_PROFILES_FILE=/path/to/fastdds_large_data.xml in every process
  that exchanges the clouds (publisher and subscriber; the participant profile below is the
  default one, so nothing else has to name it; RMW_FASTRTPS_USE_QOS_FROM_XML is not needed).
  The cvsd_ros launch file, `cvsd-demo` and `cvsd-bag play` set it unless it is already set.

  Transports: shared memory for processes on this host (16 MB segment), UDPv4 for other hosts
  with 4 MB socket buffers (Linux caps them at net.core.rmem_max / wmem_max; raise those with
  sysctl to get the full size). Discovery settings (ROS_DOMAIN_ID,
  ROS_AUTOMATIC_DISCOVERY_RANGE, ROS_STATIC_PEERS) still apply.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>cvsd_shm_large</transport_id>
        <type>SHM</type>
        <segment_size>16777216</segment_size>
        <port_queue_capacity>512</port_queue_capacity>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>cvsd_udp_large</transport_id>
        <type>UDPv4</type>
        <sendBufferSize>4194304</sendBufferSize>
        <receiveBufferSize>4194304</receiveBufferSize>
      </transport_descriptor>
    </transport_descriptors>

    <participant profile_name="cvsd_large_data_participant" is_default_profile="true">
      <rtps>
        <useBuiltinTransports>false</useBuiltinTransports>
        <userTransports>
          <transport_id>cvsd_shm_large</transport_id>
          <transport_id>cvsd_udp_large</transport_id>
        </userTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
