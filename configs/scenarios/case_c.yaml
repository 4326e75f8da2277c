# The paper's Case C (Table 4, spec §3): 15 % adverse parameter variation (plant only: mass,
# inertias, drag up, thrust coefficient down), mean wind 8.0 m/s + Dryden gusts, and
# zero-mean noise of variance 0.02 on the measured p, q, r and z. See docs/model.md.
name: case_c
description: "Paper Table 4 Case C: 15 % parameter variation, wind 8.0 m/s + Dryden gusts, noise var 0.02 on p, q, r, z"
seed: 2024
duration_s: 100.0
physics_rate_hz: 1000.0
control_rate_hz: 250.0
integrator: rk4
vehicle: f450
parameter_variation: 0.15
wind:
  mean_speed_m_s: 8.0
  direction_from_deg: 45.0     # not given by the paper: from the north-east, loads both axes
  gusts: true                  # MIL-F-8785C low altitude, W20 = mean speed
  min_airspeed_m_s: 1.0
  min_altitude_ft: 10.0
  update_rate_hz: 100.0
noise:
  gyro_variance_rad2_s2: [0.02, 0.02, 0.02]
  position_variance_m2: [0.0, 0.0, 0.02]
trajectory:
  kind: circle
  radius_m: 6.0
  period_s: 30.0
  climb_height_m: 5.0
  climb_time_s: 60.0
  duration_s: 100.0
  center_paper_m: [0.0, 0.0, 0.0]
  yaw_rad: 0.0
initial: {}
