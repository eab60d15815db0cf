<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Default Fast DDS participant profile of rccmarl (env.sh points FASTRTPS_DEFAULT_PROFILES_FILE,
  the name Jazzy's Fast DDS 2.14 reads, and FASTDDS_DEFAULT_PROFILES_FILE here unless you set
  your own; until 2026-12-16 only the second was set, so this file was silently not loaded). Fast DDS announces a new participant 5 times 100 ms apart by
  default; with several nodes starting at once on 2 cores an announcement is sometimes missed
  and discovery then waits for the 3 s periodic announcement. More, faster initial
  announcements make node start-up match in well under a second, and a 0.5 s periodic
  announcement bounds any remaining stall (cheap: the traffic stays on loopback). Discovery
  range (LOCALHOST) is still set by ROS_AUTOMATIC_DISCOVERY_RANGE.

  Transport: UDPv4 only, no shared memory. Fast DDS's shared-memory transport keeps each sample
  in the writer's segment (512 KiB by default) until every reader's port has taken it, so one
  reader that stops reading fills it: with agent 3 SIGSTOPped (or SIGKILLed where the dead
  process is not noticed, as in CI), the sim's segment held 12-14 of vehicle 3's camera frames
  and then no camera frame reached any agent, and the whole system stopped
  (tests/agent/test_agent_node.py::test_agent_keeps_driving_when_a_neighbour_hangs).
  Loopback sockets share nothing between processes; reliable QoS retransmits what a full
  socket drops; the 4 MiB socket buffers (capped by net.core.rmem_max / wmem_max) hold a few
  ticks of every camera.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>rccmarl_udp</transport_id>
      <type>UDPv4</type>
      <sendBufferSize>4194304</sendBufferSize>
      <receiveBufferSize>4194304</receiveBufferSize>
    </transport_descriptor>
  </transport_descriptors>
  <participant profile_name="rccmarl_default_participant" is_default_profile="true">
    <rtps>
      <userTransports>
        <transport_id>rccmarl_udp</transport_id>
      </userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>
      <builtin>
        <discovery_config>
          <initialAnnouncements>
            <count>10</count>
            <period>
              <sec>0</sec>
              <nanosec>50000000</nanosec>
            </period>
          </initialAnnouncements>
          <leaseAnnouncement>
            <sec>0</sec>
            <nanosec>500000000</nanosec>
          </leaseAnnouncement>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
</profiles>
