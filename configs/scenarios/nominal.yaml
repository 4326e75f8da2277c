# The paper's nominal simulation (Table 3, spec §3-§4): exact parameters, no wind, no noise,
# the ascending circle. See docs/model.md.
name: nominal
description: "Paper Table 3: ascending circle R 6 m, period 30 s, climb 5 m over 60 s, 100 s; no disturbances"
seed: 2024
duration_s: 100.0
physics_rate_hz: 1000.0
control_rate_hz: 250.0
integrator: rk4
vehicle: f450
parameter_variation: 0.0
wind:
  mean_speed_m_s: 0.0
  gusts: false
noise: {}                      # all variances 0
trajectory:
  kind: circle                 # paper z-up frame: x = R sin wt, y = R cos wt, z = h min(t, tc)/tc
  radius_m: 6.0
  period_s: 30.0
  climb_height_m: 5.0
  climb_time_s: 60.0
  duration_s: 100.0
  center_paper_m: [0.0, 0.0, 0.0]
  yaw_rad: 0.0
initial: {}                    # the circle's first point (N 6, E 0) on the ground, yaw 0
