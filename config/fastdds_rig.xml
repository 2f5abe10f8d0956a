<?xml version="1.0" encoding="UTF-8" ?>
<!--
  tensegrity_mpc rig-network transport (TENSEGRITY_DDS_PROFILE=rig): the two-computer
  set-up, rig PC and operator PC on one link. A template: tensegrity_mpc.dds_profile fills
  in @ADDRESS@ (the IPv4 address of TENSEGRITY_DDS_INTERFACE) and the peers (this PC and
  TENSEGRITY_DDS_PEERS) and writes the result to a runtime directory. UDPv4 with every
  socket bound to that one address, discovery by unicast towards the listed peers only, no
  multicast, no shared memory. It limits what the nodes send and listen to; it does not
  authenticate (a host that knows the address and port can still send to them: use a
  firewall or SROS2 for that). doc/ros.md, README "Two computers".
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>tensegrity_udp_rig</transport_id>
        <type>UDPv4</type>
        <interfaceWhiteList>
          <address>@ADDRESS@</address>
        </interfaceWhiteList>
        <maxInitialPeersRange>32</maxInitialPeersRange>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="tensegrity_rig" is_default_profile="true">
      <rtps>
        <builtin>
          <metatrafficUnicastLocatorList>
            <locator><udpv4><address>@ADDRESS@</address></udpv4></locator>
          </metatrafficUnicastLocatorList>
          <initialPeersList>
            <locator><udpv4><address>@ADDRESS@</address></udpv4></locator>
            <!-- @PEERS@ -->
          </initialPeersList>
        </builtin>
        <defaultUnicastLocatorList>
          <locator><udpv4><address>@ADDRESS@</address></udpv4></locator>
        </defaultUnicastLocatorList>
        <userTransports>
          <transport_id>tensegrity_udp_rig</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
