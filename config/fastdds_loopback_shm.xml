<?xml version="1.0" encoding="UTF-8" ?>
<!--
  tensegrity_mpc alternative transport, measured in doc/ros.md, not the default
  (TENSEGRITY_DDS_PROFILE=loopback_shm): fastdds_loopback.xml plus shared memory with a
  50 ms port health check instead of Fast DDS's 1000 ms. Selected by
  tensegrity_mpc.dds_profile,
  which also sets ROS_AUTOMATIC_DISCOVERY_RANGE=SYSTEM_DEFAULT: with LOCALHOST rmw_fastrtps
  would add shared memory and UDPv4 on every interface to these transports. doc/ros.md.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>tensegrity_udp_loopback</transport_id>
        <type>UDPv4</type>
        <interfaceWhiteList>
          <address>127.0.0.1</address>
        </interfaceWhiteList>
        <maxInitialPeersRange>32</maxInitialPeersRange>
      </transport_descriptor>
      <transport_descriptor>
        <transport_id>tensegrity_shm</transport_id>
        <type>SHM</type>
        <healthy_check_timeout_ms>50</healthy_check_timeout_ms>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="tensegrity_loopback_shm" is_default_profile="true">
      <rtps>
        <builtin>
          <metatrafficUnicastLocatorList>
            <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
          </metatrafficUnicastLocatorList>
          <initialPeersList>
            <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
          </initialPeersList>
        </builtin>
        <defaultUnicastLocatorList>
          <locator><udpv4><address>127.0.0.1</address></udpv4></locator>
        </defaultUnicastLocatorList>
        <userTransports>
          <transport_id>tensegrity_shm</transport_id>
          <transport_id>tensegrity_udp_loopback</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
