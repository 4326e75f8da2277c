# PX4 SITL or `sim-bridge run` on this machine: the autopilot sends its offboard/API
# link to UDP 14540 (as MAVSDK expects); we listen there and answer whoever sent.
#   companion fly --link udp_sitl
link:
  url: "udpin://0.0.0.0:14540"
  source_system: 1
  source_component: 191
