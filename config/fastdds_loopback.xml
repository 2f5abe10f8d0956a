<?xml version="1.0" encoding="UTF-8" ?>
<!--
  tensegrity_mpc default transport (Fast DDS 2.14, rmw_fastrtps): loopback only.
  UDPv4 with every socket bound to 127.0.0.1; discovery by unicast towards 127.0.0.1 (the
  well-known ports of participants 0-31 of the domain), no multicast; no shared-memory
  transport (no /dev/shm/fastrtps_* files, no port health check that stalls a publisher
  after a peer's kill -9). Selected by tensegrity_mpc.dds_profile (TENSEGRITY_DDS_PROFILE),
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
    </transport_descriptors>
    <participant profile_name="tensegrity_loopback" is_default_profile="true">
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
          <transport_id>tensegrity_udp_loopback</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
