"""``sim-bridge run``: the simulated F450 behind an emulated PX4, over MAVLink 2."""

from __future__ import annotations

import asyncio
import math
import sys
from pathlib import Path

from companion import jsonio
from companion.config import EXIT_CONFIG_ERROR
from companion.vehicle import load_vehicle

from ..params import ParamStore, px4_definitions
from ..rig import RIG_PARAMS, add_rig_arguments, load_rig_and_sticks
from ..scenario import load_scenario
from ..simulation import SimulatedVehicle
from .autopilot import EmulatedPx4
from .server import EVENT_FORMAT, BridgeServer, TruthRecorder

# As PX4 SITL: the offboard/API link sends to 14540 from 14580, the GCS link to 14550 from 18570.
DEFAULT_LINKS = ("udpout://127.0.0.1:14540?bind=14580",)
DEFAULT_GCS_LINKS = ("udpout://127.0.0.1:14550?bind=18570",)


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "run", help="run the simulated vehicle as an emulated PX4 over MAVLink (HIL bridge)",
        description="The simulated F450 behind an emulated PX4 Pixhawk over MAVLink 2. Without --link/--gcs-link "
                    "it uses PX4 SITL's endpoints: sends to UDP 127.0.0.1:14540 (offboard/API, from port 14580) "
                    "and 127.0.0.1:14550 (GCS, from 18570), answering whoever last sent to it. Prints one JSON "
                    "line when ready (links, local ports, pty names) and a JSON summary at the end.")
    p.add_argument("--scenario", default="hover", help="scenario name or path (wind, noise, seed, rates, start)")
    p.add_argument("--vehicle", default=None, help="vehicle name or path (default: the scenario's)")
    p.add_argument("--link", action="append", default=None, metavar="URL",
                   help="offboard/API link (PX4 Onboard stream profile), repeatable: udpin://, udpout://, "
                        "tcpin://, tcpout://, serial:///dev/ttyX:BAUD, pty://")
    p.add_argument("--gcs-link", action="append", default=None, metavar="URL",
                   help="ground-station link (PX4 Normal stream profile), repeatable")
    clock = p.add_mutually_exclusive_group()
    clock.add_argument("--lockstep", action="store_true",
                       help="advance simulated time only on the client's setpoints (see docs/bridge.md)")
    clock.add_argument("--speed", type=float, default=1.0, help="real-time factor (default 1 = real time)")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="stop after S simulated seconds (default: run until interrupted)")
    p.add_argument("--log", default=None, metavar="PATH", help="write the vehicle's truth (FlightLog .npz) here")
    p.add_argument("--tlog", default=None, metavar="PATH",
                   help="write the first link's MAVLink traffic as a .tlog (further links: PATH.1, PATH.2 …)")
    p.add_argument("--params", default=None, metavar="FILE",
                   help="persistent parameter file (QGC .params format): loaded if present, rewritten on change")
    p.add_argument("--load-params", action="append", default=None, metavar="QGC_PARAMS",
                   help="load a QGroundControl .params file at start (after --params), repeatable")
    p.add_argument("--signing-key", default=None, metavar="HEX",
                   help="MAVLink 2 signing key, 64 hex digits (32 bytes), on every link")
    p.add_argument("--signing-key-file", default=None, metavar="FILE",
                   help="where the signing key lives (PX4: the SD card): read at start if present, "
                        "rewritten when a SETUP_SIGNING changes it")
    p.add_argument("--start-in-offboard", action="store_true",
                   help="start armed in OFFBOARD at the scenario's start, as if the companion had already "
                        "taken over (for lockstep comparisons with the in-process runner; not PX4 behaviour)")
    add_rig_arguments(p)
    p.add_argument("--battery-pct", type=float, default=100.0, help="battery charge at start [%%]")
    p.add_argument("--status-interval", type=float, default=10.0, metavar="S",
                   help="print a JSON status line every S wall-clock seconds")
    p.set_defaults(func=run_command)


def _fail(msg: str) -> int:
    print(f"sim-bridge run: {msg}", file=sys.stderr)
    return EXIT_CONFIG_ERROR


def run_command(args) -> int:
    if not (math.isfinite(args.speed) and 0.01 <= args.speed <= 1000.0):
        return _fail(f"--speed must be in 0.01..1000, got {args.speed}")
    if args.duration is not None and not (math.isfinite(args.duration) and args.duration > 0):
        return _fail(f"--duration must be > 0 s, got {args.duration}")
    if not 0.0 <= args.battery_pct <= 100.0:
        return _fail(f"--battery-pct must be in 0..100, got {args.battery_pct}")
    key = None
    key_text = args.signing_key
    if key_text is None and args.signing_key_file and Path(args.signing_key_file).exists():
        from companion.signing import read_key_file

        # a private file only, as the companion's (ConfigError: exit 2 naming the file)
        key = read_key_file(args.signing_key_file, "--signing-key-file", allow_empty=True)
    elif key_text is not None:
        try:
            key = bytes.fromhex(key_text)
        except ValueError:
            key = b""
        if len(key) != 32:
            return _fail("the signing key must be 64 hex digits (32 bytes)")
        if not any(key):
            key = None
    scenario = load_scenario(args.scenario)          # ConfigError → exit 2 in sim_bridge.cli
    vehicle = load_vehicle(args.vehicle or scenario.vehicle)
    rig, track = load_rig_and_sticks(args)          # ConfigError → exit 2
    params = ParamStore(px4_definitions(vehicle), path=args.params)
    for f in ([str(RIG_PARAMS)] if rig is not None else []) + (args.load_params or []):
        unknown = params.load_qgc(f, persist=args.params is not None)
        if unknown:
            print(f"sim-bridge run: {f}: {len(unknown)} parameter(s) not in this vehicle, skipped: "
                  f"{', '.join(unknown[:20])}{' …' if len(unknown) > 20 else ''}", file=sys.stderr)
    links = [(u, "onboard") for u in (args.link or [])] + [(u, "normal") for u in (args.gcs_link or [])]
    if not links:
        links = [(u, "onboard") for u in DEFAULT_LINKS] + [(u, "normal") for u in DEFAULT_GCS_LINKS]
    from companion.link import parse_connection
    for u, _ in links:
        try:
            parse_connection(u)
        except ValueError as exc:
            return _fail(str(exc))
    return asyncio.run(_main(args, scenario, vehicle, params, links, key, rig, track))


async def _main(args, scenario, vehicle, params, links, key, rig=None, track=None) -> int:
    sim = SimulatedVehicle(scenario, vehicle, rig=rig)
    recorder = TruthRecorder() if args.log else None
    ap = EmulatedPx4(sim, params, sysid=int(params["MAV_SYS_ID"]), compid=1,
                     start_in_offboard=args.start_in_offboard, battery_start_fraction=args.battery_pct / 100.0,
                     recorder=recorder, rc_track=track)
    server = BridgeServer(ap, clock="lockstep" if args.lockstep else "realtime", speed=args.speed,
                          duration_s=args.duration, status_interval_s=args.status_interval)
    server.signing_key_file = args.signing_key_file
    try:
        for i, (url, profile) in enumerate(links):
            tlog = None
            if args.tlog:
                tlog = args.tlog if i == 0 else f"{args.tlog}.{i}"
            try:
                await server.add_link(url, profile, tlog_path=tlog, signing_key=key)
            except OSError as exc:
                print(f"sim-bridge run: {exc}", file=sys.stderr)
                return 1
        summary = await server.run()
    finally:
        await server.close()
    if recorder is not None:
        meta = {"source": "sim-bridge run", "scenario": scenario.name, "scenario_source": str(scenario.source),
                "seed": scenario.seed, "vehicle": vehicle.name, "clock": server.clock, "speed": server.speed,
                "control_rate_hz": sim.control_rate_hz, "physics_rate_hz": sim.physics_rate_hz,
                "parameter_variation": float(scenario.parameter_variation),
                "rig": rig.name if rig is not None else None}
        path = recorder.flight_log(meta).save(args.log)
        summary["log"] = str(Path(path))
    print(jsonio.dumps({"format": EVENT_FORMAT, **summary}), flush=True)
    return 0 if server.tick_errors == 0 else 1
