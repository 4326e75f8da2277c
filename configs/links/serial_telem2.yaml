# Pixhawk 6X TELEM2 to the companion computer's UART at 921600 baud
# (PX4: MAV_1_CONFIG = TELEM 2, MAV_1_MODE = Onboard, SER_TEL2_BAUD = 921600).
# Raspberry Pi: /dev/ttyAMA0 (enable_uart=1, serial console off); Jetson: /dev/ttyTHS1;
# a USB-UART adapter: /dev/ttyUSB0. The user needs the dialout group (see systemd/).
#   companion fly --link serial_telem2
link:
  url: "serial:///dev/ttyAMA0:921600"
  source_system: 1
  source_component: 191
# 921600 baud carries ~92 kB/s; 250 Hz of ATTITUDE (40 B) + HIGHRES_IMU (74 B) and 125 Hz of
# LOCAL_POSITION_NED (40 B) is ~34 kB/s, leaving room for PX4's other streams.
streams:
  ATTITUDE: 250
  HIGHRES_IMU: 250
  LOCAL_POSITION_NED: 125
