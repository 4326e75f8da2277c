# The F450 of f450.yaml as PX4's SIH models a quadrotor, for comparing the bridge with PX4 SIH on
# the same plant (benchmarks/px4_loops.py, tests/test_px4_loops.py): SIH has no rotor inertia
# (no reaction torque of the motors' spin-up, which makes this airframe's yaw kick) and only
# linear drag (SIH_KDV, set to drag_linear_n_s_m). Everything else is f450.yaml's.
name: f450_sih
mass_kg: 1.4
inertia_kg_m2: [2.11e-2, 2.19e-2, 3.66e-2]
rotor_inertia_kg_m2: 0.0
thrust_coeff_n_s2: 1.105e-5
torque_to_thrust_m: 7.3e-2
arm_length_m: 0.225
rotor_speed_max_rad_s: 1000.0
rotor_speed_min_rad_s: 0.0
motor_time_constant_s: 0.03
drag_linear_n_s_m: [0.05, 0.05, 0.05]
drag_quadratic_n_s2_m2: [0.0, 0.0, 0.0]
rotational_damping_n_m_s: [0.005, 0.005, 0.005]
gravity_m_s2: 9.80665
