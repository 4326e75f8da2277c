"""The companion process: ``companion fly`` flies a PX4 vehicle (or the HIL bridge) over MAVLink.

Layout (pure cores first, asyncio only in :mod:`.flight`):

* :mod:`.settings`  – the companion.yaml schema and loader
* :mod:`.telemetry` – MAVLink → freshest attitude/IMU/position, PX4 modes, firmware identity
* :mod:`.setpoints` – controller setpoints → MAVLink messages (type_mask semantics)
* :mod:`.safety`    – input age, observer health, finite commands, geofence, tilt
* :mod:`.signals`   – the companion's own signal log (CSV) and events
* :mod:`.flight`    – the asyncio shell: handshake, streams, time sync, state machine, loop
* :mod:`.status`    – live terminal status
* :mod:`.fly`, :mod:`.plot`, :mod:`.demo` – the subcommands
"""
