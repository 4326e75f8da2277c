# NDI-FTSMC gains made by sim-bridge tune (Optuna 5.1.0, TPE + median pruning) on 2026-12-17 06:54 UTC:
#   sim-bridge tune --space configs/tuning/case_c.yaml --trials 200 --workers 2 --study case_c --timeout 300 --out out/tune/case_c_t300
# space configs/tuning/case_c.yaml; study 'case_c'; best trial #42 of 44 finished; objective 0.000642576
# (mean over case_c x seeds [3001, 3002, 3003]; ndi_ftsmc, actuators mode, take-off phase).
# The other values are those of configs/gains/default.yaml (its comments are not kept). Tuned:
#   position.k_p[north,east] in [2, 14] (log) = 4.197
#   position.k_p[down] in [2.5, 15] (log) = 3.179
#   position.k_i[north,east] in [1, 12] (log) = 11.77
#   position.k_i[down] in [3, 30] (log) = 10.51
#   position.K_f[north,east] in [1.5, 12] (log) = 5.362
#   position.K_f[down] in [3, 25] (log) = 6.897
#   position.boundary_layer[north,east] in [0.3, 2.5] (log) = 0.6846
#   position.boundary_layer[down] in [0.3, 2] (log) = 0.3899
#   attitude.k_p[roll,pitch] in [3, 15] (log) = 8.013
#   attitude.k_i[roll,pitch] in [2, 15] (log) = 9.934
#   model.position_filter_gain_1_s in [0.5, 8] (log) = 1.156
# Shipped as configs/gains/tuned.yaml: that run's out/tune/case_c_t300/gains.yaml with only `name` (case_c ->
# tuned) changed, and (after the run) its position_px4_modes / attitude_px4_modes sections set to
# default.yaml's new ones (the tuner flies actuators mode: they do not enter its objective). Report, convergence, importances and the 4-scenario x 10-seed comparison:
# docs/results/tuning_case_c/, docs/tuning.md. It beats default.yaml and paper.yaml on Cases A, B and C over
# seeds 2024-2033 (not the training seeds), not default on nominal.
name: tuned
description: sim-bridge tune, study case_c, trial 42 (configs/tuning/case_c.yaml)
position:
  k_p: [4.197, 4.197, 3.179]
  k_i: [11.77, 11.77, 10.51]
  K_f: [5.362, 5.362, 6.897]
  eta_f: [0.25, 0.25, 0.01]
  lambda_f: [0.08, 0.08, 0.05]
  alpha_f: 0.6
  beta_f: 0.7
  boundary_layer: [0.6846, 0.6846, 0.3899]
  terminal_eps: 0.01
  integral_band: [0.5, 0.5, 0.5]
  integral_limit: [2, 2, 2]
position_px4_modes:     # not tuned: configs/gains/default.yaml's since 2026-12-17 06:40 (link delay, docs/control.md §4)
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
attitude_px4_modes:     # not tuned: as default.yaml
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
attitude:
  k_p: [8.013, 8.013, 2.45]
  k_i: [9.934, 9.934, 2.5]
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
  attitude_ff_second_derivative: false, position_filter_gain_1_s: 1.156, observer_torque: px4_model}
observer: {model: mlnn_f450, gamma: 80.0, beta: 1600.0, upsilon: 0.008, learning_rate_hidden: 1000.0,
  bias_learning_rate_hidden: 1000.0, learning_rate_output: 1000.0, bias_learning_rate_output: 1000.0}
