# FS-i6 stick script for the test rig (companion/rc.py format; t_s = vehicle time since the
# bridge started). The companion arms and switches to Offboard itself (--arming auto) after its
# 1.5 s pre-stream; the throttle sits at mid-stick (hover thrust through PX4's curve). Roll,
# pitch and yaw steps as PX4's Stabilized maps them (MPC_MAN_TILT_MAX 25 deg on the rig: 0.4 of
# the stick = 10 deg), then the pilot moves the mode switch (SwC) to the middle, Stabilized.
sticks:
  - {t_s: 0.0, throttle: 0.0, mode_slot: 1}
  - {t_s: 2.5, throttle: 0.0, roll: 0.4, mode_slot: 1}
  - {t_s: 3.5, throttle: 0.0, pitch: -0.4, mode_slot: 1}
  - {t_s: 4.5, throttle: 0.0, yaw: 0.5, mode_slot: 1}
  - {t_s: 5.0, throttle: 0.0, mode_slot: 1}
  - {t_s: 6.0, throttle: 0.0, mode_slot: 4}
