# FS-i6 stick script for the rig against real PX4 (tests/test_px4_rig.py): t_s counts from the
# moment PX4 first armed (the companion arms it, --arming auto), so the moves come at the same
# instants of the flight however long PX4 took to boot and align. SwC up (slot 1, Stabilized)
# while the companion asks for Offboard and arms; a roll step the companion flies as PX4's
# Stabilized maps it (0.4 x MPC_MAN_TILT_MAX 25 deg = 10 deg); SwC to the middle (slot 4,
# Stabilized): PX4 changes mode, the companion yields; then SwA, the kill switch.
time_from: armed
sticks:
  - {t_s: 0.0, throttle: 0.0, mode_slot: 1}
  - {t_s: 1.0, throttle: 0.0, roll: 0.4, mode_slot: 1}
  - {t_s: 3.0, throttle: 0.0, mode_slot: 1}
  - {t_s: 4.0, throttle: 0.0, mode_slot: 4}
  - {t_s: 5.0, throttle: 0.0, mode_slot: 4, kill: true}
