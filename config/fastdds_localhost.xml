<?xml version="1.0" encoding="UTF-8" ?>
<!--
  lhdyn_ros: keep every DDS packet on this host.
  Built-in transports are switched off; participants use shared memory and UDPv4 bound to 127.0.0.1 only,
  discovery is unicast to 127.0.0.1 (no multicast). Used by the tests and the demo through
  FASTRTPS_DEFAULT_PROFILES_FILE (see lhdyn_ros/rosenv.py).
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>lhdyn_shm</transport_id>
      <type>SHM</type>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>lhdyn_udp_lo</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList>
        <address>127.0.0.1</address>
      </interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>

  <participant profile_name="lhdyn_loopback" is_default_profile="true">
    <rtps>
      <useBuiltinTransports>false</useBuiltinTransports>
      <userTransports>
        <transport_id>lhdyn_shm</transport_id>
        <transport_id>lhdyn_udp_lo</transport_id>
      </userTransports>
      <builtin>
        <metatrafficUnicastLocatorList>
          <locator>
            <udpv4><address>127.0.0.1</address></udpv4>
          </locator>
        </metatrafficUnicastLocatorList>
        <initialPeersList>
          <locator>
            <udpv4><address>127.0.0.1</address></udpv4>
          </locator>
        </initialPeersList>
      </builtin>
    </rtps>
  </participant>
</profiles>
