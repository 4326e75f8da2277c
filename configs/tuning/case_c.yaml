# Tuning space of `sim-bridge tune` (docs/tuning.md): the NDI-FTSMC gains on the paper's Case C
# (15 % parameter variation, 8 m/s wind + Dryden gusts, noise on p, q, r, z), flown as
# `sim-bridge evaluate` flies it (ground start, take-off phase, the 100 s circle, MLNN observer,
# actuators mode). The training seeds (3001-3003) are not among the comparison's (2024-2033):
# the comparison scores the winner on flights the tuner never saw.
#
#   sim-bridge tune --space configs/tuning/case_c.yaml --workers 2 --out out/tune/case_c
name: case_c
description: "NDI-FTSMC outer and attitude loop on Case C, 3 seeds, position MSE + small effort/saturation terms"
base: default                 # configs/gains/default.yaml gives every value not tuned here
parameters:                   # ranges around default.yaml and paper.yaml (both inside)
  - {gain: position.k_p, axes: [north, east], low: 2.0, high: 14.0, scale: log}
  - {gain: position.k_p, axes: [down], low: 2.5, high: 15.0, scale: log}
  - {gain: position.k_i, axes: [north, east], low: 1.0, high: 12.0, scale: log}
  - {gain: position.k_i, axes: [down], low: 3.0, high: 30.0, scale: log}
  - {gain: position.K_f, axes: [north, east], low: 1.5, high: 12.0, scale: log}
  - {gain: position.K_f, axes: [down], low: 3.0, high: 25.0, scale: log}
  - {gain: position.boundary_layer, axes: [north, east], low: 0.3, high: 2.5, scale: log}
  - {gain: position.boundary_layer, axes: [down], low: 0.3, high: 2.0, scale: log}
  - {gain: attitude.k_p, axes: [roll, pitch], low: 3.0, high: 15.0, scale: log}
  - {gain: attitude.k_i, axes: [roll, pitch], low: 2.0, high: 15.0, scale: log}
  - {gain: model.position_filter_gain_1_s, low: 0.5, high: 8.0, scale: log}
flights:
  scenarios: [case_c]
  seeds: [3001, 3002, 3003]
  controller: ndi_ftsmc
  output_mode: actuators
  takeoff: true
objective:
  mse_weights: {x: 1.0, y: 1.0, z: 1.0, phi: 0.1, theta: 0.1, psi: 0.1}   # per m^2, per rad^2
  effort_weight: 0.001        # per (N m)^2 of mean |tau|^2
  saturation_weight: 0.001    # per unit fraction of the trajectory at a limit
  crash_penalty: 1.0          # >> a good flight's ~1e-3
  trip_penalty: 0.1
study:
  trials: 200                 # an upper bound: the time-out ends this run first on 2 cores
  timeout_s: 300
  sampler_seed: 13
  startup_trials: 10
  prune_startup_trials: 6
  prune_warmup_flights: 0
  enqueue_base: true
compare:
  gains: [default, paper]
  scenarios: [nominal, case_a, case_b, case_c]
  seeds: 10
  plot_scenario: case_c
