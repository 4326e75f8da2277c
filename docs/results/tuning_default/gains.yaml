# NDI-FTSMC gains made by sim-bridge tune (Optuna 5.1.0, TPE + median pruning) on 2026-12-17 11:38 UTC:
#   sim-bridge tune --space configs/tuning/default.yaml --trials 1000 --workers 2 --study default --timeout 480 --out out/tune/default_batch
# space configs/tuning/default.yaml; study 'default'; best trial #298 of 312 finished; objective 0.88407
# (mean over case_c, nominal, case_a, case_b x seeds [3001, 3002, 3003]; ndi_ftsmc, actuators mode, take-off phase).
# The other values are those of configs/gains/default.yaml (its comments are not kept). Tuned:
#   position.k_p[north,east] in [3.5, 10] (log) = 5.117
#   position.k_i[north,east] in [1.5, 10] (log) = 9.372
#   position.K_f[north,east] in [2.5, 10] (log) = 4.307
#   position.boundary_layer[north,east] in [0.5, 2] (log) = 0.7991
#   position.k_p[down] in [3, 12] (log) = 4.11
#   position.k_i[down] in [5, 25] (log) = 12.18
#   position.boundary_layer[down] in [0.35, 1.5] (log) = 1.403
#   attitude.k_p[roll,pitch] in [4, 12] (log) = 11.81
#   attitude.k_i[roll,pitch] in [3, 12] (log) = 3.817
name: default
description: sim-bridge tune, study default, trial 298 (configs/tuning/default.yaml)
position:
  k_p: [5.117, 5.117, 4.11]
  k_i: [9.372, 9.372, 12.18]
  K_f: [4.307, 4.307, 10.98]
  eta_f: [0.25, 0.25, 0.01]
  lambda_f: [0.08, 0.08, 0.05]
  alpha_f: 0.6
  beta_f: 0.7
  boundary_layer: [0.7991, 0.7991, 1.403]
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
  k_p: [11.81, 11.81, 2.45]
  k_i: [3.817, 3.817, 2.5]
  K_f: [142.2, 137, 41]
  eta_f: [23.7, 22.8, 27.3]
  lambda_f: [0.05, 0.05, 0.05]
  alpha_f: 0.6
  beta_f: 0.7
  boundary_layer: [5, 5, 4]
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
