"""DDS (uXRCE-DDS) link to PX4."""
