# companion fly: the companion computer's flight configuration (schema: companion/app/settings.py).
# Every key is optional (defaults shown); `companion fly --help` lists the command-line overrides.

link:
  # MAVSDK-style connection string. PX4 SITL / the bridge send to UDP 14540 (the offboard port);
  # on a Pixhawk 6X use TELEM2: serial:///dev/ttyAMA0:921600 (see configs/links/).
  url: "udpin://0.0.0.0:14540"
  source_system: 1            # a companion shares the vehicle's system id ...
  source_component: 191       # ... as MAV_COMP_ID_ONBOARD_COMPUTER
  target_system: 0            # 0 = the first PX4 autopilot heard
  heartbeat_timeout_s: 10.0
  command_timeout_s: 1.0
  command_retries: 3
  heartbeat_rate_hz: 1.0
  signing_key_file: null      # 32 raw bytes or 64 hex digits; then everything we send is signed
  tlog: true                  # <log dir>/flight.tlog (QGroundControl, mavlogdump)
  tlog_control_rate_hz: 10.0  # the 250 Hz streams and the setpoints at ~10 Hz in the .tlog (0 = all;
                              # signals.mcap has them at the full rate: docs/companion.md, "Logs")

streams:                      # SET_MESSAGE_INTERVAL, Hz (0 = leave PX4's default)
  ATTITUDE: 250
  HIGHRES_IMU: 250
  LOCAL_POSITION_NED: 250
  EXTENDED_SYS_STATE: 10
  HEARTBEAT: 10               # a pilot's mode change is seen within 0.1 s instead of 1 s
  SYS_STATUS: 2
  BATTERY_STATUS: 1

loop:
  trigger: attitude           # a cycle per new ATTITUDE (lockstep-friendly), or `timer`
  rate_hz: 250                # timer rate; with `attitude`, the watchdog period is 1.5 / rate
  sync_inputs: auto           # wait for the IMU/position of the attitude's instant (auto: on for
                              # the HIL bridge, whose streams share one clock; off for PX4)
  sync_grace_s: 0.02          # ... but not longer than this (a late datagram on a busy machine)
  stream_check_s: 1.0         # vehicle seconds over which stream rates are checked before take-off
  stream_rate_tolerance: 0.5  # warn below 50 % of min(asked, what the stream's source gives)
  stream_min_hz:              # what the controller needs: a slower stream is refused (exit 4)
    ATTITUDE: 100             # the loop's trigger
    HIGHRES_IMU: 100
    LOCAL_POSITION_NED: 50
  prestream_s: 1.5            # setpoints streamed before asking for OFFBOARD (PX4 needs a stream)
  status_period_s: 1.0

controller:
  name: ndi_ftsmc             # sim_bridge.controllers: ndi_ftsmc, cascaded_pid, ...
  output: rates               # rates | attitude | actuators (actuators: PX4 < 1.14 or the bridge only);
                              # rates: the companion runs position + attitude loops on the observer's rates
  gains: default              # configs/gains name or path (default = the project's tuning; paper = Table 2)
  vehicle: f450

flight:
  arming: auto                # auto: ask OFFBOARD and arm; pilot: wait for the pilot to do both
  scenario: nominal           # fly this scenario's trajectory (the paper's ascending circle)
  trajectory: null            # or a trajectory YAML (kind: circle | hover | step)
  duration_s: null            # seconds on the trajectory before landing (null: the trajectory's)
  takeoff: auto               # auto = climb (PX4 and the bridge alike): a take-off phase, straight up
                              # takeoff_height_m over takeoff_time_s, hold until settled, then the
                              # trajectory's clock starts (event trajectory_start); none: the trajectory
                              # starts on the ground and its reference runs away during the lift-off
  takeoff_height_m: 1.0
  takeoff_time_s: 3.0
  takeoff_settle_radius_m: 0.15
  takeoff_timeout_s: 15.0
  anchor_heading: true        # reference yaw offset by the heading at take-off (position always anchored)
  land_detector: auto         # autopilot | heuristic | auto (PX4's landed state on PX4, heuristic on the bridge)
  pilot_wait_s: 120
  land_speed_m_s: 0.7
  landed_hold_s: 0.5
  land_timeout_s: 30
  end_wait_s: 5               # after a takeover / safe action, keep watching this long

safety:
  input_max_age_s: 0.1        # attitude, IMU or position older than this → safe action
  max_tilt_deg: 45
  geofence:                   # NED box around the take-off point (z down, the ground at 0)
    min_ned_m: [-30, -30, -20]
    max_ned_m: [30, 30, 1]
  observer_unhealthy_max_s: 0.5
  action: hold                # hold = PX4 AUTO_LOITER, land = PX4 AUTO_LAND
  start_tolerance_m: 1.0      # refuse to take off if the vehicle moved this much during the
                              # pre-take-off checks, or the trajectory starts this high
  start_tilt_max_deg: 20.0    # refuse to take off if the vehicle stands tilted more than this
  autopilot_params: check     # refuse (exit 4) if PX4's parameters do not fit the vehicle;
                              # accept = fly anyway, warned (docs/companion.md, "PX4's parameters")

log:
  dir: "logs/companion/{time}"
  truth: null                 # the bridge's truth log, for the honest metric
  plots: true
