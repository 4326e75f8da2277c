"""The HIL bridge: the simulated F450 behind an emulated PX4 Pixhawk, over MAVLink 2.

* :mod:`.modes`     PX4 custom modes (px4_custom_mode.h) and their encoding
* :mod:`.battery`   the simulated battery
* :mod:`.autopilot` :class:`EmulatedPx4`, the synchronous core: commander (arming, modes,
                    failsafes, land detector), setpoints, commands, parameters, telemetry
* :mod:`.server`    the asyncio shell: links, real-time / --speed / lockstep pacing, truth log
* :mod:`.cli`       ``sim-bridge run``
* :mod:`.hil`       ``sim-bridge hil``: the simulator side for a real PX4 (HIL_SENSOR in/out)
* :mod:`.harness`   BridgeProcess: the bridge as a child process on free ports (tests, demos)

The parameter store is sim_bridge.params; the MAVLink link companion.link.

See docs/bridge.md.
"""
