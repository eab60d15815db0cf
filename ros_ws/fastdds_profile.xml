<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Default Fast DDS participant profile of rccmarl. env.sh points FASTRTPS_DEFAULT_PROFILES_FILE
  (the name Jazzy's Fast DDS 2.14 reads) and FASTDDS_DEFAULT_PROFILES_FILE (3.x) here unless you
  set your own. Until 2026-12-16 only the second was set, so no profile was ever loaded.

  Transports: shared memory with a 16 MiB segment (default 512 KiB), then UDPv4.
  Fast DDS keeps each sample in the writer's segment until every reader's port has taken it, so
  a reader that stops reading (hung, or killed where the platform does not report the dead
  process, as in CI) fills the writer's segment, and from then on no reader gets any of that
  writer's large samples. With the default size the sim's segment held 12-14 of a stopped
  agent's camera frames and then no camera frame reached any agent: the whole system stopped
  (tests/agent/test_agent_node.py::test_agent_keeps_driving_when_a_neighbour_hangs). 16 MiB
  holds about 400 frames of 38 KiB: about 40 s at 10 Hz before the same happens, time for the
  sim's unresponsive-vehicle handling and a person to act. UDP only (tried) removes the stall
  but made the attacker miss its 80 ms deadline on every frame in the live attack tests.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>rccmarl_shm</transport_id>
      <type>SHM</type>
      <segment_size>16777216</segment_size>
    </transport_descriptor>
    <transport_descriptor>
      <transport_id>rccmarl_udp</transport_id>
      <type>UDPv4</type>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="rccmarl_default_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>rccmarl_shm</transport_id>
        <transport_id>rccmarl_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
    </rtps>
  </participant>
</profiles>
