# Take off (minimum-jerk climb over 4 s) to 2 m above the origin and hold; no disturbances.
name: hover
description: "Take off to 2 m and hold for 30 s; no disturbances"
seed: 1
duration_s: 30.0
trajectory:
  kind: hover
  position_ned_m: [0.0, 0.0, -2.0]
  takeoff_time_s: 4.0
  yaw_rad: 0.0
  duration_s: 30.0
initial: {}                    # on the ground below the point
