# A mission in the trajectory frame (north/east/up from the take-off point): companion.mission
# plans it (straight legs, stops, holds, yaw towards the next point). companion fly --mission this
# (or --trajectory this) flies it.
kind: waypoints
takeoff_alt_m: 3.0
speed_m_s: 2.0
waypoints:
  - {north_m: 5.0, east_m: 0.0, up_m: 3.0, hold_s: 1.0}
  - {north_m: 5.0, east_m: 5.0, up_m: 4.0}
  - {north_m: 0.0, east_m: 5.0, up_m: 4.0, yaw_deg: 90}
end: rtl
