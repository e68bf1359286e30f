<?xml version="1.0" encoding="UTF-8" ?>
<!--
  The stage's graph on this host only, over UDP on the loopback interface, without Fast DDS's
  shared-memory transport (piezo_bringup.discovery sets it as FASTRTPS_DEFAULT_PROFILES_FILE,
  with ROS_AUTOMATIC_DISCOVERY_RANGE=SUBNET so that rmw_fastrtps keeps these transports).

  Why not shared memory: Fast DDS 2.14 (Jazzy) does not recover from a peer killed with SIGKILL
  while it held a port's lock or buffers. In the hardware soak, after a recorder and viewers had
  been SIGKILLed, a publisher froze for good (SharedMemManager::Port::regenerate_port, waiting on
  an interprocess mutex), and a new recorder lost whole batches (2 runs of 2 beside two busy
  loops; 0 of 1 with this profile). ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST would bring shared
  memory back: rmw_fastrtps then sets its own transports over this file.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <transport_descriptors>
      <transport_descriptor>
        <transport_id>piezo_udp_loopback</transport_id>
        <type>UDPv4</type>
        <interfaceWhiteList>
          <address>127.0.0.1</address>
        </interfaceWhiteList>
      </transport_descriptor>
    </transport_descriptors>
    <participant profile_name="piezo_loopback_participant" is_default_profile="true">
      <rtps>
        <userTransports>
          <transport_id>piezo_udp_loopback</transport_id>
        </userTransports>
        <useBuiltinTransports>false</useBuiltinTransports>
      </rtps>
    </participant>
  </profiles>
</dds>
