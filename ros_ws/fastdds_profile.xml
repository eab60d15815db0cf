<?xml version="1.0" encoding="UTF-8" ?>
<!--
  Default Fast DDS participant profile of rccmarl (env.sh points FASTDDS_DEFAULT_PROFILES_FILE
  here unless you set your own). Fast DDS announces a new participant 5 times 100 ms apart by
  default; with several nodes starting at once on 2 cores an announcement is sometimes missed
  and discovery then waits for the 3 s periodic announcement. More, faster initial
  announcements make node start-up match in well under a second, and a 0.5 s periodic
  announcement bounds any remaining stall (cheap: the traffic stays on loopback). Discovery
  range (LOCALHOST) is still set by ROS_AUTOMATIC_DISCOVERY_RANGE.
-->
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <participant profile_name="rccmarl_default_participant" is_default_profile="true">
    <rtps>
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
