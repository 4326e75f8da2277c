# Settling-time test: take off to 2 m, then an ideal 1 m step north at t = 10 s.
name: step
description: "Take off to 2 m (4 s), hold, then a 1 m north step at 10 s; no disturbances"
seed: 1
duration_s: 25.0
trajectory:
  kind: step
  position_ned_m: [0.0, 0.0, -2.0]
  takeoff_time_s: 4.0
  axis: north
  size: 1.0
  step_time_s: 10.0
  smoothing_s: 0.0             # ideal step (derivatives 0); > 0 for a minimum-jerk move
  duration_s: 25.0
initial: {}
