# NDI-FTSMC gains for the torque path over PX4's uXRCE-DDS bridge (outputs thrust_torque and
# motors, companion/dds): PX4 v1.15's bridge carries odometry and setpoints at 100 Hz with one
# to two cycles (10-20 ms) of round trip, where default.yaml's torque loop (tuned at 250 Hz, no
# delay) trips: benchmarks/dds_torque_rate.py. Hand-picked, not tuned (2026-12-24): default.yaml
# with its position loop replaced by position_px4_modes (the outer loop that flies PX4's slower
# inner loops) and a slower attitude loop: roll/pitch k_p 3.5 (11.81), K_f 40 (142.2/137),
# boundary layer 10 rad/s (5), eta_f 10 (23.7/22.8); yaw k_p 2.0, K_f 30, layer 5, eta_f 10.
# In-process, actuators at 100 Hz with 2 cycles of delay (benchmarks/dds_torque_rate.py): nominal
# x 2.3e-3 m2, phi 4.4e-3 rad2 (default.yaml: 7.4e-2 and 1.7e-1, peak tilt 65.8 deg). Flown on
# PX4 v1.15.3 SIH over DDS in thrust_torque and motors from take-off to disarm
# (tests/test_px4_companion.py -k dds). `companion fly` takes this file for thrust_torque and
# motors unless --gains says otherwise.
name: dds_torque
description: default.yaml slowed for PX4's 100 Hz uXRCE-DDS bridge (hand-picked, not tuned)
position:
  k_p: [2.5, 2.5, 2.5]
  k_i: [1.0, 1.0, 2.0]
  K_f: [3.0, 3.0, 10.98]
  eta_f: [0.25, 0.25, 0.01]
  lambda_f: [0.08, 0.08, 0.05]
  alpha_f: 0.6
  beta_f: 0.7
  boundary_layer: [1.0, 1.0, 3.0]
  terminal_eps: 0.01
  integral_band: [0.5, 0.5, 0.5]
  integral_limit: [2, 2, 2]
position_px4_modes:
  k_p: [2.5, 2.5, 2.5]
  k_i: [1.0, 1.0, 2.0]
  K_f: [3.0, 3.0, 10.98]
  eta_f: [0.25, 0.25, 0.01]
  lambda_f: [0.08, 0.08, 0.05]
  alpha_f: 0.6
  beta_f: 0.7
  boundary_layer: [1.0, 1.0, 3.0]
  terminal_eps: 0.01
  integral_band: [0.5, 0.5, 0.5]
  integral_limit: [2, 2, 2]
attitude:
  k_p: [3.5, 3.5, 2.0]
  k_i: [1.5, 1.5, 2.5]
  K_f: [40.0, 40.0, 30.0]
  eta_f: [10.0, 10.0, 10.0]
  lambda_f: [0.05, 0.05, 0.05]
  alpha_f: 0.6
  beta_f: 0.7
  boundary_layer: [10.0, 10.0, 5.0]
  terminal_eps: 0.01
  integral_band: [0.3, 0.3, 0.3]
  integral_limit: [0.5, 0.5, 0.5]
attitude_px4_modes:
  k_p: [4.0, 4.0, 2.45]
  k_i: [2.0, 2.0, 2.5]
  K_f: [142.2, 137, 41]
  eta_f: [23.7, 22.8, 27.3]
  lambda_f: [0.05, 0.05, 0.05]
  alpha_f: 0.6
  beta_f: 0.7
  boundary_layer: [5, 5, 4]
  terminal_eps: 0.01
  integral_band: [0.3, 0.3, 0.3]
  integral_limit: [0.5, 0.5, 0.5]
limits:
  tilt_max_deg: 35.0
  tilt_max_takeoff_deg: 12.0
  thrust_min_norm: 0.08
  thrust_max_norm: 0.95
  speed_max_xy_m_s: 8.0
  speed_max_z_m_s: 3.0
  accel_max_m_s2: 15.0
  rate_max_deg_s: [220, 220, 200]
  torque_max_fraction: 1.0
  angular_accel_max_rad_s2: 200.0
model: {cancel_drag: true, gyroscopic: true, rotational_damping: true, attitude_ff_time_constant_s: 0.03,
  attitude_ff_second_derivative: false, position_filter_gain_1_s: 2.0, observer_torque: px4_model}
observer: {model: mlnn_f450, gamma: 80.0, beta: 1600.0, upsilon: 0.008, learning_rate_hidden: 1000.0,
  bias_learning_rate_hidden: 1000.0, learning_rate_output: 1000.0, bias_learning_rate_output: 1000.0}
