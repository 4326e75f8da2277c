# The paper's test rig (§4.5): the F450 on a safety stand with a spherical ball joint, attitude
# free, position pinned. The paper gives no numbers for the stand; these are a typical 3-D
# printed ball-joint stand's, to be measured on the real one (docs/model.md, "The test rig"):
# the pivot a few centimetres below the centre of mass (battery on top makes it top-heavy:
# an inverted pendulum), a 30-degree tilt cone, light friction.
name: f450_stand
description: "F450 on a ball-joint safety stand: pivot 1.0 m above the ground, 4 cm below the CoM, 30 deg cone"
pivot_ned_m: [0.0, 0.0, -1.0]
pivot_below_com_m: 0.04
tilt_max_deg: 30.0
viscous_friction_n_m_s: 0.002
coulomb_friction_n_m: 0.005
coulomb_smoothing_rad_s: 0.02
stop_frequency_hz: 50.0
stop_damping_ratio: 0.7
