# The paper's ascending circle (nominal scenario: R 6 m, period 30 s, climb 5 m over 60 s, 100 s)
# with its first point at PX4's local origin instead of 6 m north of it: PX4's local frame starts
# where its EKF started, i.e. where the vehicle stands, so the circle's centre is 6 m south.
# Used by `sim-bridge px4-session` (the companion through real PX4 SITL).
kind: circle
radius_m: 6.0
period_s: 30.0
climb_height_m: 5.0
climb_time_s: 60.0
duration_s: 100.0
center_paper_m: [0.0, -6.0, 0.0]
yaw_rad: 0.0
