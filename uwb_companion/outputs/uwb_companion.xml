<?xml version="1.0"?>
<!--
  uwb-companion MAVLink dialect (documented in docs/mavlink.md).

  ardupilotmega.xml (and through it common.xml, standard.xml, minimal.xml, uAvionix.xml,
  icarous.xml, loweheiser.xml, cubepilot.xml, csAirLink.xml) is included unchanged, copied from
  pymavlink 2.4.50, so every ArduPilot message decodes.

  Our message id 62400 lies outside every range allocated in the mavlink/mavlink all.xml
  (0-299 and 300-9999 common, 8000-8999 ASLUAV, 10001-10999 uAvionix, 10150-10199 loweheiser,
  11000-11999 ardupilotmega, 42000-42999 icarous, 50000-50099 cubepilot, 52000-52099 csAirLink,
  60000-60049 storm32, 60050-60099 AVSSUAS) and outside the window all.xml reserves for the next
  allocations (52100 up to 60000).

  Dialect version: the UWB_COMPANION_DIALECT_VERSION enum below (1). Bump it on any change to a
  message of this file; a receiver compares it with the version it was generated from.
-->
<mavlink>
  <include>ardupilotmega.xml</include>
  <dialect>62</dialect>
  <enums>
    <enum name="UWB_COMPANION_DIALECT_VERSION">
      <description>Version of the uwb-companion dialect (the messages of uwb_companion.xml).</description>
      <entry value="1" name="UWB_COMPANION_DIALECT_VERSION_CURRENT">
        <description>Version 1: UWB_NEIGHBOUR.</description>
      </entry>
    </enum>
    <enum name="UWB_NEIGHBOUR_FLAGS" bitmask="true">
      <description>Validity and state of a UWB_NEIGHBOUR estimate.</description>
      <entry value="1" name="UWB_NEIGHBOUR_FLAGS_RANGE_VALID">
        <description>The range is observable (its std is well below the range); otherwise only the direction is meaningful.</description>
      </entry>
      <entry value="2" name="UWB_NEIGHBOUR_FLAGS_TRACKED">
        <description>The estimate comes from the tracker (fused over packets), not a single packet.</description>
      </entry>
      <entry value="4" name="UWB_NEIGHBOUR_FLAGS_COASTING">
        <description>No packet from this neighbour recently: the estimate is predicted and its uncertainty grows.</description>
      </entry>
      <entry value="8" name="UWB_NEIGHBOUR_FLAGS_AUTOPILOT_TIME">
        <description>time_usec is in the autopilot's boot time (TIMESYNC converged); otherwise it is the companion's monotonic time.</description>
      </entry>
    </enum>
  </enums>
  <messages>
    <message id="62400" name="UWB_NEIGHBOUR">
      <description>Relative position of one swarm neighbour estimated by UWB TDoA on the companion, with its full uncertainty. For logs and ground tools; routed on the companion (mavlink-router, MAVProxy), not through the autopilot.</description>
      <field type="uint64_t" name="time_usec" units="us">Timestamp of the estimate (see UWB_NEIGHBOUR_FLAGS_AUTOPILOT_TIME).</field>
      <field type="uint16_t" name="neighbour_id">802.15.4 short address of the neighbour (also its track id).</field>
      <field type="float" name="x" units="m">Position of the neighbour, body FRD, X (forward).</field>
      <field type="float" name="y" units="m">Position of the neighbour, body FRD, Y (right).</field>
      <field type="float" name="z" units="m">Position of the neighbour, body FRD, Z (down).</field>
      <field type="float[6]" name="covariance" units="m^2">Upper triangle of the position covariance, body FRD, row-major: xx, xy, xz, yy, yz, zz. NaN in the first element if unknown.</field>
      <field type="float" name="azimuth" units="rad">Direction in body FRD: atan2(y, x), -pi..pi, positive to the right.</field>
      <field type="float" name="elevation" units="rad">Direction in body FRD: angle above the body XY plane, positive up.</field>
      <field type="float" name="range" units="m">Distance to the neighbour (meaningful when UWB_NEIGHBOUR_FLAGS_RANGE_VALID).</field>
      <field type="float" name="range_std" units="m">Standard deviation of range.</field>
      <field type="float" name="angle_std" units="rad">Standard deviation of the direction (cone half-angle, 1 sigma).</field>
      <field type="uint16_t" name="flags" enum="UWB_NEIGHBOUR_FLAGS" display="bitmask">Validity and state flags.</field>
      <field type="uint8_t" name="receivers_used">Receivers in the last solution fused.</field>
      <field type="uint32_t" name="packets_fused">Packets fused into this track since it started.</field>
      <field type="uint16_t" name="age_ms" units="ms">Time since the last packet fused (saturates at 65535).</field>
      <field type="uint8_t" name="dialect_version">UWB_COMPANION_DIALECT_VERSION of the sender.</field>
    </message>
  </messages>
</mavlink>
