# NDI-FTSMC gains: the paper's Table 2 (Akhtar et al. 2024) mapped onto the corrected
# structure of companion/control/ndi_ftsmc.py (derivation: docs/control.md §4).
#
# Surface per axis:   s = de + k_p e + k_i int(e) + lambda_f sig(e)^alpha_f
#   s = 0 is exactly the paper's desired dynamics de = -k_p e - k_i int(e) (its NDI "y_d dot"),
#   plus the terminal term; k_i is the integral action (clamped, frozen under saturation).
# Reaching law:       ds = -K_f sat(s/Phi) - eta_f sig(s)^beta_f   (boundary layer Phi)
# All gains are in the units of the virtual control of their loop:
#   position: m/s^2 (the paper's u_x, u_y, u_z are accelerations: T = m(g + u_z)/(c phi c theta));
#   attitude: rad/s^2. The paper's attitude u_p is a torque (it inverts the torque input
#   matrix B_p), so its kappa_f and eta_f [N m] are divided by the nominal inertia here.
# Position axes are NED [north, east, down]; the paper's frame is z-up ENU (paper x = east,
# paper y = north), so paper y -> north, paper x -> east, paper z -> down.
name: paper
description: "Table 2 of Akhtar et al. 2024 mapped onto the corrected NDI-FTSMC"
position:
  k_p: [10.0, 10.0, 5.0]        # Table 2 k_p: y, x, z
  k_i: [3.25, 3.5, 5.0]         # Table 2 k_i: y, x, z
  K_f: [2.5, 2.5, 4.0]          # Table 2 kappa_f: y, x, z [m/s^2]
  eta_f: [0.25, 0.25, 0.01]     # Table 2 eta_f: y, x, z
  lambda_f: [0.08, 0.08, 0.05]  # Table 2 lambda_fy, lambda_fx, lambda_fz
  alpha_f: 0.6                  # not in Table 2 (chosen): 0 < alpha < 1
  beta_f: 0.7                   # not in Table 2 (chosen): 0 < beta < 1
  boundary_layer: [1.0, 1.0, 1.0]   # Phi [m/s], chosen: (K_f + eta_f Phi^beta)/Phi = 2.75, 2.75, 4.01 1/s inside the layer
  terminal_eps: 0.01            # [m] C1 core of sig(e)^alpha (bounded derivative)
  integral_band: [0.5, 0.5, 0.5]    # [m] chosen: integrate only while |e| < band (anti-windup)
  integral_limit: [2.0, 2.0, 2.0]   # [m s] anti-windup clamp
attitude:
  k_p: [5.0, 5.0, 2.5]          # Table 2 k_p: phi, theta, psi
  k_i: [3.75, 3.75, 2.5]        # Table 2 k_i: phi, theta, psi
  K_f: [142.2, 137.0, 41.0]     # Table 2 kappa_f 3, 3, 1.5 N m / (Ix, Iy, Iz) [rad/s^2]
  eta_f: [23.7, 22.8, 27.3]     # Table 2 eta_f 0.5, 0.5, 1.0 N m / (Ix, Iy, Iz)
  lambda_f: [0.05, 0.05, 0.05]  # not in Table 2 (chosen, as the outer loop's lambda_fz)
  alpha_f: 0.6                  # chosen
  beta_f: 0.7                   # chosen
  boundary_layer: [5.0, 5.0, 4.0]   # Phi [rad/s], chosen: (K_f + eta_f Phi^beta)/Phi ~ 43, 42, 28 1/s inside the layer
  terminal_eps: 0.01            # [rad]
  integral_band: [0.3, 0.3, 0.3]    # [rad] chosen
  integral_limit: [0.5, 0.5, 0.5]   # [rad s]
limits:
  tilt_max_deg: 35.0
  thrust_min_norm: 0.08         # as MPC_THR_MIN
  thrust_max_norm: 0.95         # as MPC_THR_MAX
  speed_max_xy_m_s: 8.0         # chosen, bound on the velocity command (as MPC_XY_VEL_MAX)
  speed_max_z_m_s: 3.0          # chosen (as MPC_Z_VEL_MAX_UP)
  accel_max_m_s2: 15.0
  rate_max_deg_s: [220.0, 220.0, 200.0]   # as MC_ROLLRATE_MAX, MC_PITCHRATE_MAX, MC_YAWRATE_MAX
  torque_max_fraction: 1.0
  angular_accel_max_rad_s2: 200.0
model:
  cancel_drag: true
  gyroscopic: true
  rotational_damping: true
  attitude_ff_time_constant_s: 0.03
  attitude_ff_second_derivative: false
  position_filter_gain_1_s: 0.0   # the paper filters nothing; default.yaml uses 2 1/s against the z noise
  observer_torque: px4_model   # attitude/rates modes: model of PX4's loops (docs/control.md §5)
observer:                       # companion/estimation/config.py OBSERVER_SCHEMA, Table 2
  model: mlnn_f450
  gamma: 238.0
  beta: 205.0
  upsilon: 0.008
