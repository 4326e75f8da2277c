# NDI-FTSMC gains: the default. Made by sim-bridge tune (Optuna 5.1.0, TPE, batched simulator) on
# 2026-12-17 11:38 UTC (docs/tuning.md, "The four-scenario space"; the run's report in
# docs/results/tuning_default/):
#   sim-bridge tune --space configs/tuning/default.yaml --workers 2 --out out/tune/default_batch
# best trial #298 of 312 finished, objective 0.88407 = its worst scenario's mean flight objective
# relative to the previous default (hand_tuned.yaml) on the training seeds: nominal and Cases
# A-C x seeds 3001-3003, ndi_ftsmc (MLNN observer), actuators mode, take-off phase. On the
# unseen seeds 2024-2033 against hand_tuned.yaml: nominal -11.6 %, Case A -9.9 %, Case B
# -12.7 %, Case C -19.3 % (and against paper.yaml -37 %, -73 %, -71 %, -70 %).
# Tuned (the ranges of configs/tuning/default.yaml): position k_p, k_i, K_f, boundary_layer of
# north/east (shared), k_p, k_i, boundary_layer of down; attitude k_p, k_i of roll/pitch. Every
# other value is hand_tuned.yaml's, so the attitude/rates modes (position_px4_modes,
# attitude_px4_modes, model.position_filter_gain_1_s) fly as before.
# Same structure and units as paper.yaml: position per NED axis [north, east, down],
# attitude per [roll, pitch, yaw]; virtual-control units (m/s^2, rad/s^2).
name: default
description: "sim-bridge tune of the corrected NDI-FTSMC (configs/tuning/default.yaml, trial 298)"
position:
  k_p: [5.117, 5.117, 4.11]
  k_i: [9.372, 9.372, 12.18]
  K_f: [4.307, 4.307, 10.98]
  eta_f: [0.25, 0.25, 0.01]
  lambda_f: [0.08, 0.08, 0.05]
  alpha_f: 0.6
  beta_f: 0.7
  boundary_layer: [0.7991, 0.7991, 1.403]   # Phi [m/s]
  terminal_eps: 0.01
  integral_band: [0.5, 0.5, 0.5]    # [m]
  integral_limit: [2, 2, 2]   # [m s]
# Position loop for the attitude and rates output modes: PX4's attitude P / rate PID sit
# inside the outer loop there and are slower than the NDI, so the outer loop is slower too
# (hand-picked, docs/control.md §5; without this section those modes use the gains above and
# the actuator-tuned outer loop oscillates at ~1 Hz around PX4's attitude loop).
# Down axis: the hand tuning's in-layer slope (K_f/Phi = 15.7 1/s on top of k_p 6.86; hand_tuned.yaml) made
# the vertical loop ring at 2-3 Hz with 32 ms of round trip between companion and PX4 (thrust
# 0.08 <-> 0.68) and that shook the attitude loose; here k_p 2.5, k_i 2, Phi 3 m/s (in-layer
# slope 3.7 1/s) with the same K_f, so outside the layer the authority that lifts Case C (15 %
# heavier, 15 % less thrust) is unchanged. Margin: benchmarks/link_delay_margin.py.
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
  boundary_layer: [5, 5, 4]   # Phi [rad/s]
  terminal_eps: 0.01
  integral_band: [0.3, 0.3, 0.3]    # [rad]
  integral_limit: [0.5, 0.5, 0.5]   # [rad s]
# Attitude (angle) loop for the rates output mode, where its command is PX4's rate setpoint
# and PX4's rate PID, not the NDI torque, turns it (in attitude mode PX4 runs this loop on
# board): roll/pitch k_p 4, k_i 2 (as PX4's MC_ROLL_P 6.5 with no I, rather than the hand-tuned torque
# loop's 7 / 7.35, which oscillated at 1.1 Hz with 32 ms of round trip). Yaw as above.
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
  tilt_max_takeoff_deg: 12.0    # PX4's MPC_TILTMAX_LND; raised to tilt_max_deg at 0.2 rad/s after lift-off
  thrust_min_norm: 0.08
  thrust_max_norm: 0.95
  speed_max_xy_m_s: 8.0
  speed_max_z_m_s: 3.0
  accel_max_m_s2: 15.0
  rate_max_deg_s: [220, 220, 200]
  torque_max_fraction: 1.0
  angular_accel_max_rad_s2: 200.0
model:
  cancel_drag: true
  gyroscopic: true
  rotational_damping: true
  attitude_ff_time_constant_s: 0.03
  attitude_ff_second_derivative: false
  position_filter_gain_1_s: 2.0   # complementary filter position/velocity [1/s]
  observer_torque: px4_model   # attitude/rates modes: model of PX4's loops (docs/control.md §5)
observer:                       # companion/estimation/config.py OBSERVER_SCHEMA
  model: mlnn_f450
  # The project's observer gain (docs/observer.md): a double error pole at -40 rad/s instead
  # of Table 2's 238/205 (poles -237 and -0.86 rad/s, whose slow pole makes the estimate lean
  # on the network). It leaves room for a faster online law: with these rates the adaptive
  # loop's gain K/beta is <= 11 % of its stability bound gamma*beta (benchmarks/observer_kernel.py).
  gamma: 80.0
  beta: 1600.0
  upsilon: 0.008                # Table 2
  learning_rate_hidden: 1000.0  # theta of the sigmoid layers (normalised units)
  bias_learning_rate_hidden: 1000.0
  learning_rate_output: 1000.0
  bias_learning_rate_output: 1000.0
