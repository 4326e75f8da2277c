# DJI F450 quadrotor as in Akhtar et al. 2024, Table 1, plus what a real vehicle needs.
# SI units; names carry them. Validated on load (companion/vehicle.py).
name: f450
mass_kg: 1.4                          # m
inertia_kg_m2: [2.11e-2, 2.19e-2, 3.66e-2]   # Ix, Iy, Iz
rotor_inertia_kg_m2: 1.28e-4          # I_r
thrust_coeff_n_s2: 1.105e-5           # b: T_i = b * omega_i^2
# The paper's d = 7.3e-2 read as the rotor torque-to-thrust ratio (spec §2):
# reaction torque of rotor i = k_tau * T_i.
torque_to_thrust_m: 7.3e-2
arm_length_m: 0.225                   # l (X frame: moment arm l/sqrt(2) on roll and pitch)
# Not in the paper (documented defaults, docs/model.md):
rotor_speed_max_rad_s: 1000.0         # 950 KV motors on 4S, 10" props, loaded
rotor_speed_min_rad_s: 0.0
motor_time_constant_s: 0.03           # first-order motor lag
drag_linear_n_s_m: [0.05, 0.05, 0.05]
drag_quadratic_n_s2_m2: [0.03, 0.03, 0.03]
rotational_damping_n_m_s: [0.005, 0.005, 0.005]
gravity_m_s2: 9.80665
