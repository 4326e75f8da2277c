# NDI-FTSMC gains: the project's own hand tuning (docs/control.md §4): configs/gains/default.yaml
# until 2026-12-17, when the tuner's result replaced it (docs/tuning.md). The figures measured
# before then with "the default gains" were flown with these; `--gains hand_tuned` flies them.
# Produced by benchmarks/tune_gains.py (coordinate descent, factors 0.7 / 1.4, horizontal
# axes shared) started from configs/gains/paper.yaml, cost = true-state position MSE
# (x + y + z) of the full 100 s nominal + case_c flights:
#   .venv/bin/python benchmarks/tune_gains.py --start configs/gains/paper.yaml --rounds 2 --observer mlnn --robust; then (observer retrained) attitude.K_f back to Table 2, model.position_filter_gain_1_s: 2 and one more round: --start <that> --rounds 1 --observer mlnn --robust
# Same structure and units as paper.yaml: position per NED axis [north, east, down],
# attitude per [roll, pitch, yaw]; virtual-control units (m/s^2, rad/s^2).
name: hand_tuned
description: "project tuning of the corrected NDI-FTSMC (benchmarks/tune_gains.py)"
position:
  k_p: [4.9, 4.9, 6.86]
  k_i: [4.55, 4.9, 13.72]
  K_f: [4.9, 4.9, 10.98]
  eta_f: [0.25, 0.25, 0.01]
  lambda_f: [0.08, 0.08, 0.05]
  alpha_f: 0.6
  beta_f: 0.7
  boundary_layer: [0.98, 0.98, 0.7]   # Phi [m/s]
  terminal_eps: 0.01
  integral_band: [0.5, 0.5, 0.5]    # [m]
  integral_limit: [2, 2, 2]   # [m s]
# Position loop for the attitude and rates output modes: PX4's attitude P / rate PID sit
# inside the outer loop there and are slower than the NDI, so the outer loop is slower too
# (hand-picked, docs/control.md §5; without this section those modes use the gains above and
# the actuator-tuned outer loop oscillates at ~1 Hz around PX4's attitude loop).
# Down axis: the actuator tuning's in-layer slope (K_f/Phi = 15.7 1/s on top of k_p 6.86) made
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
  k_p: [7, 7, 2.45]
  k_i: [7.35, 7.35, 2.5]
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
# board): roll/pitch k_p 4, k_i 2 (as PX4's MC_ROLL_P 6.5 with no I, rather than the torque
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
