<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Fast DDS participant profile for a stereo_dic graph spread over several hosts
  (docs/multihost.md). Give it to every process of the graph on every host, and to the camera
  driver:
      export FASTRTPS_DEFAULT_PROFILES_FILE=/path/to/fastdds_multihost.xml
      export FASTDDS_DEFAULT_PROFILES_FILE=/path/to/fastdds_multihost.xml

  UDPv4 only: no shared memory, so two "hosts" that share a kernel (network namespaces, or
  containers on one machine) talk over the network as two machines do; large socket buffers,
  so that a 1-10 MB message (the reference images, a burst of tracks) is not lost to a full
  receive buffer (the kernel caps them at net.core.rmem_max / wmem_max: raise those on the
  hosts, docs/multihost.md). Discovery stays as ROS_AUTOMATIC_DISCOVERY_RANGE and
  ROS_STATIC_PEERS say (multicast on the subnet, or unicast to the peers listed).
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>stereo_dic_udp_large</transport_id>
      <type>UDPv4</type>
      <sendBufferSize>8388608</sendBufferSize>
      <receiveBufferSize>8388608</receiveBufferSize>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="stereo_dic_multihost" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>stereo_dic_udp_large</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
