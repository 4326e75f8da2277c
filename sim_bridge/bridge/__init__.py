"""The HIL bridge: the simulated F450 behind an emulated PX4 Pixhawk, over MAVLink 2.

* :mod:`.modes`     PX4 custom modes (px4_custom_mode.h) and their encoding
* :mod:`.battery`   the simulated battery
* :mod:`.autopilot` :class:`EmulatedPx4`, the synchronous core: commander (arming, modes,
                    failsafes, land detector), setpoints, commands, parameters, telemetry
* :mod:`.server`    the asyncio shell: links, real-time / --speed / lockstep pacing, truth log
* :mod:`.cli`       ``sim-bridge run``

See docs/bridge.md.
"""
