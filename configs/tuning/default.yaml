# Tuning space of `sim-bridge tune` (docs/tuning.md) for the DEFAULT gains: the NDI-FTSMC
# actuator-mode loops (sections position, attitude) on all four of the paper's scenarios,
# flown as `sim-bridge evaluate` flies them (ground start, take-off phase, the 100 s circle,
# MLNN observer, actuators mode), on the batched simulator (sim_bridge/batch.py: a batch of
# 12 trials x 10 flights at a time, the same numbers as the runner's flights to ~1e-12).
#
# Tuned: only what the actuator mode alone flies (position, attitude). Not tuned:
# position_px4_modes and attitude_px4_modes (PX4's attitude/rates modes, retuned for the link
# delay, docs/control.md §5) and model.position_filter_gain_1_s (every output mode filters the
# position with it: tuning it would change the PX4-mode flights and their link-delay margin),
# the vertical K_f (the authority that lifts Case C's heavier, weaker vehicle), yaw, the limits
# and the observer.
#
# The objective is relative to today's default.yaml on each flight, and a trial's value is
# its WORST scenario's mean: a new default has to be better than the old one on every
# scenario, not on the mean (the runner-mode run of this space, with the plain mean over its
# flights, found a winner 4 % better on Cases A-C and 8.5 % worse on nominal; docs/tuning.md).
#
# Training seeds 3001-3003 (a scenario's random streams: Case A/B/C; nominal has none and is
# flown once), disjoint from the comparison's seeds 2024-2033.
#
#   sim-bridge tune --space configs/tuning/default.yaml --workers 2 --out out/tune/default
#
# Its run of 2026-12-17 (base and comparison then named "default", the same numbers as
# hand_tuned.yaml) made configs/gains/default.yaml: 9 min 22 s, 312 trials; the winner beat the
# hand-tuned gains on all four scenarios over 10 unseen seeds (docs/tuning.md).
name: default
description: "NDI-FTSMC actuator-mode loops on nominal + Case A/B/C (seeds 3001-3003), batched, worst scenario relative to default.yaml"
# the hand-tuned gains (configs/gains/default.yaml until this space's run replaced it) give
# every value not tuned here, trial 0 and the relative objective's 1.0
base: hand_tuned
parameters:                   # ranges around default.yaml (inside)
  - {gain: position.k_p, axes: [north, east], low: 3.5, high: 10.0, scale: log}
  # horizontal k_i <= 10: with k_i 11.8 (tuned.yaml) the documented 1 m step overshoots by
  # 0.35 m (bound 0.10 m, tests/test_ndi_ftsmc.py); k_i 9 at k_p 4.9 still holds it (3.9 cm)
  - {gain: position.k_i, axes: [north, east], low: 1.5, high: 10.0, scale: log}
  - {gain: position.K_f, axes: [north, east], low: 2.5, high: 10.0, scale: log}
  - {gain: position.boundary_layer, axes: [north, east], low: 0.5, high: 2.0, scale: log}
  - {gain: position.k_p, axes: [down], low: 3.0, high: 12.0, scale: log}
  - {gain: position.k_i, axes: [down], low: 5.0, high: 25.0, scale: log}
  - {gain: position.boundary_layer, axes: [down], low: 0.35, high: 1.5, scale: log}
  - {gain: attitude.k_p, axes: [roll, pitch], low: 4.0, high: 12.0, scale: log}
  - {gain: attitude.k_i, axes: [roll, pitch], low: 3.0, high: 12.0, scale: log}
flights:
  scenarios: [case_c, nominal, case_a, case_b]
  seeds: [3001, 3002, 3003]  # one seed alone let a winner fit its noise (docs/tuning.md, run 1)
  controller: ndi_ftsmc
  output_mode: actuators
  takeoff: true
  simulator: batch
objective:
  # the attitude axes weigh twice case_c.yaml's (0.1): a default that wobbles in roll on the
  # nominal flight to gain on Case C is not one a user would take. (Roll/pitch 0.5 was tried
  # too: at load 4 it flew 11 trials in the budget and lost to default; docs/tuning.md.)
  mse_weights: {x: 1.0, y: 1.0, z: 1.0, phi: 0.2, theta: 0.2, psi: 0.1}   # per m^2, per rad^2
  effort_weight: 0.002        # per (N m)^2 of mean |tau|^2 (twice case_c.yaml's)
  saturation_weight: 0.001    # per unit fraction of the trajectory at a limit
  crash_penalty: 1.0          # >> a good flight's ~1e-3
  trip_penalty: 0.1
  relative_to_base: true      # each flight against default.yaml's on it (1.0 = as good)
  aggregate: worst_scenario   # a trial is as good as its worst scenario
study:
  trials: 1000                # an upper bound: the time-out ends this run first on 2 cores
  # 480 s of optimisation + the comparison (93 flights in 3 batches, ~1 min) stays under
  # 15 min on a 2-core machine
  timeout_s: 480
  sampler_seed: 13
  startup_trials: 24          # two batches of random trials before TPE models the space
  enqueue_base: true
  batch_trials: 12            # 12 trials x 10 flights = 120 vehicles per batch
compare:
  gains: [default, hand_tuned, paper]   # default: this space's winner of 2026-12-17
  scenarios: [nominal, case_a, case_b, case_c]
  seeds: 10
  plot_scenario: case_c
