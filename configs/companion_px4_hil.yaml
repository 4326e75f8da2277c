# companion fly through real PX4 SITL on the HIL bridge (sim-bridge px4-session): the project's
# defaults (configs/companion.yaml) except the stream rates PX4 v1.15 gives in SITL. Measured: PX4
# publishes its local position at the EKF's 125 Hz (EKF2 runs at 8 ms), so asking 250 Hz is
# refused by the rate check (>= 50 %); 100 Hz is asked. PX4 refuses HEARTBEAT intervals.
streams:
  ATTITUDE: 250
  HIGHRES_IMU: 250
  LOCAL_POSITION_NED: 100
  EXTENDED_SYS_STATE: 10
  HEARTBEAT: 0
  SYS_STATUS: 2
  BATTERY_STATUS: 1
