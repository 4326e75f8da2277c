"""The companion's uXRCE-DDS link to PX4 (PX4 >= 1.14's supported path for offboard thrust and
torque, and motor, setpoints): PX4's messages as DDS types (px4_msgs), their format hashes
checked against PX4's (msg_hash), the link (link)."""
