# PX4 SITL (or a HIL session) over PX4's uXRCE-DDS bridge: PX4's uxrce_dds_client talks to the
# Micro XRCE-DDS Agent on this machine (`../shared/xrce-agent/xrce-agent udp4 -p 8888`), which
# publishes PX4's topics in DDS domain 0; PX4's MAVLink on UDP 14540 is the side link for its
# parameters and version (PX4 v1.15 has neither over DDS). docs/companion.md, "uXRCE-DDS".
#   companion fly --link dds_sitl --output thrust_torque
link:
  url: "dds://0?mavlink=udpin://0.0.0.0:14540"
  source_system: 1
  source_component: 191
# PX4 v1.15's bridge sends vehicle_odometry and sensor_combined at 100 Hz (EKF2_PREDICT_US
# 10 ms; measured 99.8-101 Hz on SITL, tests/test_px4_companion.py -k dds): the loop runs at that rate, and
# a stream is refused below 4/5 of it.
streams:
  ATTITUDE: 100
  HIGHRES_IMU: 100
  LOCAL_POSITION_NED: 100
loop:
  rate_hz: 100
  stream_min_hz:
    ATTITUDE: 80
    HIGHRES_IMU: 80
    LOCAL_POSITION_NED: 50
