# Tuning space of `sim-bridge tune` (docs/tuning.md) for the DEFAULT gains: the NDI-FTSMC
# actuator-mode loops (sections position, attitude, model) on all four of the paper's
# scenarios, flown as `sim-bridge evaluate` flies them (ground start, take-off phase, the
# 100 s circle, MLNN observer, actuators mode). case_c.yaml tunes for Case C alone; its winner
# (tuned.yaml) lost on nominal by +46 % (roll error ~4x, more torque), so here nominal is one
# of the flights of every trial and the attitude error and the effort weigh more.
#
# Tuned: only what the actuator mode alone flies (position, attitude). Not tuned:
# position_px4_modes and attitude_px4_modes (PX4's attitude/rates modes, retuned for the link
# delay, docs/control.md §5) and model.position_filter_gain_1_s (every output mode filters the
# position with it: tuning it would change the PX4-mode flights and their link-delay margin),
# the vertical K_f (the authority that lifts Case C's heavier, weaker vehicle), yaw, the limits
# and the observer.
#
# Training seeds 3001, 3002 (a scenario's random streams: Case A/B/C; nominal has none and is flown
# once), disjoint from the comparison's seeds 2024-2033.
#
#   sim-bridge tune --space configs/tuning/default.yaml --workers 2 --out out/tune/default
#
# Its run (docs/tuning.md, docs/results/tuning_default/): the winner beats default on Cases
# A-C (10/10 comparison seeds each) and paper everywhere, but not default on nominal (+8.5 %,
# roll), so configs/gains/default.yaml was not replaced.
name: default
description: "NDI-FTSMC actuator-mode loops on nominal + Case A/B/C (seeds 3001-3002), position MSE + attitude error + effort"
base: default                 # configs/gains/default.yaml gives every value not tuned here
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
  # case_c first: the pruner stops a trial at the first flight where its running mean is
  # worse than the median, and Case C separates the gains most
  scenarios: [case_c, nominal, case_a, case_b]
  seeds: [3001, 3002]        # two seeds: one alone let run 1's winner fit its noise (docs/tuning.md)
  controller: ndi_ftsmc
  output_mode: actuators
  takeoff: true
objective:
  # the attitude axes weigh twice case_c.yaml's (0.1): a default that wobbles in roll on the
  # nominal flight to gain on Case C is not one a user would take. (Roll/pitch 0.5 was tried
  # too: at load 4 it flew 11 trials in the budget and lost to default; docs/tuning.md.)
  mse_weights: {x: 1.0, y: 1.0, z: 1.0, phi: 0.2, theta: 0.2, psi: 0.1}   # per m^2, per rad^2
  effort_weight: 0.002        # per (N m)^2 of mean |tau|^2 (twice case_c.yaml's)
  saturation_weight: 0.001    # per unit fraction of the trajectory at a limit
  crash_penalty: 1.0          # >> a good flight's ~1e-3
  trip_penalty: 0.1
study:
  trials: 200                 # an upper bound: the time-out ends this run first on 2 cores
  # 360 s of optimisation + the comparison (93 full flights, ~330 s at load 2) stays under
  # 15 min on a 2-core machine
  timeout_s: 360
  sampler_seed: 13
  startup_trials: 8
  prune_startup_trials: 6
  prune_warmup_flights: 0
  enqueue_base: true
compare:
  gains: [default, paper]
  scenarios: [nominal, case_a, case_b, case_c]
  seeds: 10
  plot_scenario: case_c
