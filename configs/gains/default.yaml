name: default
description: "project tuning of the corrected NDI-FTSMC (benchmarks/tune_gains.py)"
position:
  k_p: [3.0, 3.0, 3.0]
  k_i: [1.5, 1.5, 1.5]
  K_f: [3.0, 3.0, 4.0]
  eta_f: [0.5, 0.5, 0.5]
  lambda_f: [0.08, 0.08, 0.05]
  alpha_f: 0.6
  beta_f: 0.7
  boundary_layer: [0.8, 0.8, 0.8]
  terminal_eps: 0.01
  integral_limit: [2.0, 2.0, 2.0]
attitude:
  k_p: [8.0, 8.0, 4.0]
  k_i: [2.0, 2.0, 1.0]
  K_f: [40.0, 40.0, 15.0]
  eta_f: [10.0, 10.0, 4.0]
  lambda_f: [0.05, 0.05, 0.05]
  alpha_f: 0.6
  beta_f: 0.7
  boundary_layer: [1.2, 1.2, 1.0]
  terminal_eps: 0.01
  integral_limit: [0.5, 0.5, 0.5]
limits:
  tilt_max_deg: 35.0
  thrust_min_norm: 0.08
  thrust_max_norm: 0.95
  speed_max_xy_m_s: 5.0
  speed_max_z_m_s: 3.0
  accel_max_m_s2: 15.0
  rate_max_deg_s: [220.0, 220.0, 200.0]
  torque_max_fraction: 1.0
  angular_accel_max_rad_s2: 200.0
model:
  cancel_drag: true
  gyroscopic: true
  rotational_damping: true
  attitude_ff_time_constant_s: 0.03
  observer_torque: ndi
observer:
  model: mlnn_f450
