<?xml version="1.0" encoding="UTF-8"?>
<!--
  Fast DDS profiles for the itrs_ros graph (scripts/env.sh points
  FASTRTPS_DEFAULT_PROFILES_FILE here unless it is set already).

  A service answers a request only once its response writer has matched the
  caller's response reader; rmw_fastrtps waits for that at most the writer's
  max_blocking_time (100 ms by default) and then drops the answer, so a loaded
  machine could leave a new client's first call unanswered. Service writers
  (profile "service", rmw_fastrtps 8.4) wait up to 5 s instead.
-->
<dds xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">
  <profiles>
    <publisher profile_name="service">
      <qos>
        <reliability>
          <kind>RELIABLE</kind>
          <max_blocking_time>
            <sec>5</sec>
            <nanosec>0</nanosec>
          </max_blocking_time>
        </reliability>
      </qos>
    </publisher>
  </profiles>
</dds>
