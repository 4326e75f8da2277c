"""``companion fly``: fly the configured trajectory on a PX4 vehicle (or the HIL bridge) over MAVLink.

Exit codes: 0 flight completed (landed, disarmed); 2 configuration error (nothing ran);
3 the flight ended early because the pilot/autopilot took over or a safety check tripped
(the vehicle was handed to PX4's hold or land); 4 the vehicle refused or cannot fly this
(no autopilot, mode/arming denied, output mode unsupported, streams missing); 1 internal error.
"""

from __future__ import annotations

import asyncio
import signal
import sys
import time
from pathlib import Path
from typing import Any

from ..config import ConfigError, resolve_config_path
from ..messages import DDS_ACTUATOR_OUTPUTS, controller_output_mode
from .. import jsonio
from . import fault_injection
from .settings import OUTPUT_MODES, load_link_file, load_settings

CONFIG_FORMAT = "companion flight config v1"
#: the gains file of the outputs over PX4's uXRCE-DDS bridge (DDS_ACTUATOR_OUTPUTS) when none is given
DDS_TORQUE_GAINS = "dds_torque"
SUMMARY_FORMAT = "companion flight summary v1"


def add_flight_arguments(p) -> None:
    p.add_argument("--config", default=None, help="companion config (default configs/companion.yaml)")
    p.add_argument("--link", default=None, help="MAVLink connection string, e.g. udpin://0.0.0.0:14540, "
                                                 "serial:///dev/ttyAMA0:921600, or a configs/links/ file")
    p.add_argument("--output", choices=OUTPUT_MODES, default=None, help="setpoint kind sent to PX4")
    p.add_argument("--controller", default=None, help="controller name (companion.control.registry), default ndi_ftsmc")
    p.add_argument("--gains", default=None, help="gains file (configs/gains name or path)")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--trajectory", default=None, help="trajectory YAML (a file with kind: circle|hover|step)")
    g.add_argument("--scenario", default=None, help="fly this scenario's trajectory (configs/scenarios name or path)")
    g.add_argument("--mission", default=None, metavar="vehicle|PLAN",
                   help="fly a mission: 'vehicle' = the autopilot's (downloaded), or a QGroundControl .plan, or a "
                        "YAML waypoint file (kind: waypoints)")
    p.add_argument("--duration", type=float, default=None, help="seconds on the trajectory before landing")
    p.add_argument("--arming", choices=("auto", "pilot"), default=None)
    p.add_argument("--trigger", choices=("attitude", "timer"), default=None, help="loop driven by ATTITUDE or a timer")
    p.add_argument("--rate", type=float, default=None, help="loop rate, Hz (timer trigger; watchdog otherwise)")
    p.add_argument("--input-max-age", type=float, default=None, metavar="S",
                   help="safety.input_max_age_s (default 0.1 s); raise it only with a lockstep simulator, "
                        "where a stalled simulator process is not a vehicle flying on")
    p.add_argument("--accept-autopilot-params", action="store_true",
                   help="fly even if PX4's parameters do not fit the vehicle config (safety.autopilot_params: "
                        "accept; each misfit is logged as a warning)")
    p.add_argument("--log", default=None, help="log directory")
    p.add_argument("--truth", default=None, help="the bridge's truth log (sim-bridge run --log) for the honest metric")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots at the end")
    p.add_argument("--no-evaluation", action="store_true",
                   help="skip the end-of-flight evaluation (log.evaluate: false); run companion plot LOGDIR later")
    p.add_argument("--quiet", action="store_true", help="no live status line (events are still printed)")


def register(subparsers) -> None:
    p = subparsers.add_parser("fly", help="fly a trajectory on PX4 / the bridge over MAVLink",
                              description=__doc__)
    add_flight_arguments(p)
    r = p.add_argument_group("the test rig (attitude only, companion/app/flight_rig.py)")
    r.add_argument("--rig", action="store_true",
                   help="fly attitude only on the test stand: observer + inner NDI-FTSMC loop, references "
                        "from the pilot's sticks as PX4's Stabilized maps them (or --reference)")
    r.add_argument("--reference", default=None, metavar="FILE",
                   help="--rig: references from a stick script (YAML), a recorded stick file (CSV t_s,ch1,...) "
                        "or an attitude reference (CSV t_s,roll_deg,pitch_deg,yaw_deg; yaw relative to the start "
                        "heading, linear between rows) instead of the live sticks; time = time since the flight "
                        "started")
    r.add_argument("--thrust", type=float, default=None, metavar="T",
                   help="--rig: collective thrust 0..1 (default: the throttle stick through PX4's curve)")
    fault_injection.add_arguments(p)     # hidden: the tests' faults (fault_injection.py)
    p.set_defaults(func=handler)


def settings_from_args(args) -> dict[str, Any]:
    overrides: dict[str, Any] = {
        "controller.output": args.output, "controller.name": args.controller, "controller.gains": args.gains,
        "flight.duration_s": args.duration, "flight.arming": args.arming, "loop.trigger": args.trigger,
        "loop.rate_hz": args.rate, "log.dir": args.log, "log.truth": args.truth,
        "safety.input_max_age_s": args.input_max_age,
    }
    if args.scenario is not None:
        overrides["flight.scenario"] = args.scenario
        overrides["flight.trajectory"] = None
    if args.trajectory is not None:
        overrides["flight.trajectory"] = args.trajectory
    if args.mission is not None:
        overrides["flight.mission"] = args.mission
    if getattr(args, "accept_autopilot_params", False):
        overrides["safety.autopilot_params"] = "accept"
    if args.no_plots:
        overrides["log.plots"] = False
    if args.no_evaluation:
        overrides["log.evaluate"] = False
    link = args.link
    link_file = None
    if link is not None and "://" not in link:
        link_file = load_link_file(link)
        link = None
    if link_file:
        for k, v in (link_file.get("link") or {}).items():
            overrides[f"link.{k}"] = v
        for k, v in (link_file.get("streams") or {}).items():
            overrides[f"streams.{k}"] = v
        for k, v in (link_file.get("loop") or {}).items():
            if isinstance(v, dict):
                for k2, v2 in v.items():
                    overrides[f"loop.{k}.{k2}"] = v2
            else:
                overrides[f"loop.{k}"] = v
    if link is not None or "link.url" not in overrides:
        overrides["link.url"] = link      # (a link file's url is kept: --link NAME set it)
    cfg = load_settings(args.config, overrides)
    cc = cfg["controller"]
    if args.gains is None and cc["output"] in DDS_ACTUATOR_OUTPUTS and cc["gains"] in (None, "default"):
        # the torque loop over PX4's 100 Hz DDS bridge flies slower gains than the 250 Hz
        # default (configs/gains/dds_torque.yaml); a gains file named by the user is flown as given
        cc["gains"] = DDS_TORQUE_GAINS
    if args.trajectory is None and args.scenario is not None:
        cfg["flight"]["trajectory"] = None
    return cfg


def build_parts(cfg: dict):
    """Vehicle, controller and trajectory from the config; ConfigError on anything bad."""
    from ..trajectories import load_trajectory_file
    from ..vehicle import load_vehicle

    src = "companion config"
    cc = cfg["controller"]
    params = load_vehicle(cc["vehicle"])
    fl = cfg["flight"]
    if fl["mission"] and not fl["mission"].endswith((".yaml", ".yml")):
        from ..mission import Home, plan_mission
        from .flight_mission import PendingMission, mission_limits

        limits = mission_limits(cfg)
        if fl["mission"] == "vehicle":
            pending = PendingMission("vehicle", limits=limits)
        else:
            from ..mission import load_plan_file

            items, home = load_plan_file(fl["mission"])          # MissionError (exit 2) if bad
            ref = home or next((Home(i.x * 1e-7, i.y * 1e-7, 0.0) for i in items if i.x or i.y), Home(0.0, 0.0, 0.0))
            plan_mission(items, ref, limits, fl["mission"])      # checked now, planned again at the vehicle's home
            pending = PendingMission(fl["mission"], items=items, limits=limits)
        if fl["duration_s"] is not None:
            raise ConfigError(src, "flight.duration_s", "not with a mission: the mission says how long it flies")
        controller = make_controller(cc["name"], params, cc["gains"], cc["output"], src)
        return params, controller, pending, 0.0
    if fl["mission"]:
        trajectory, duration, traj_name = load_trajectory_file(fl["mission"], "trajectories")
    elif fl["trajectory"]:
        trajectory, duration, traj_name = load_trajectory_file(fl["trajectory"], "trajectories")
    else:
        trajectory, duration, traj_name = load_trajectory_file(fl["scenario"], "scenarios")
    if fl["duration_s"] is not None:
        duration = fl["duration_s"]
    try:
        setattr(trajectory, "name", traj_name)
    except AttributeError:
        pass
    controller = make_controller(cc["name"], params, cc["gains"], cc["output"], src)
    return params, controller, trajectory, float(duration)


def make_controller(name: str, params, gains: str | None, output: str, src: str = "companion config"):
    from companion.control.registry import CONTROLLERS

    if name not in CONTROLLERS:
        raise ConfigError(src, "controller.name", f"{name!r} is not a controller; known: {', '.join(sorted(CONTROLLERS))}")
    gains_path = None
    if gains:
        gains_path = resolve_config_path(gains, "gains")
        if not Path(gains_path).exists():
            raise ConfigError(src, "controller.gains", f"{gains!r}: no such file or name in configs/gains/")
        gains_path = str(gains_path)
    ctrl = CONTROLLERS[name](params, gains_path, controller_output_mode(output))
    if ctrl.output_mode is not controller_output_mode(output):
        raise ConfigError(src, "controller.output", f"controller {name} flies {ctrl.output_mode.value}, not {output}")
    return ctrl


def make_log_dir(pattern: str) -> Path:
    stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    p = Path(pattern.replace("{time}", stamp))
    if not p.is_absolute():
        p = Path.cwd() / p
    p.mkdir(parents=True, exist_ok=True)
    return p


async def _run(flight) -> int:
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        try:
            loop.add_signal_handler(sig, flight.request_stop, sig.name)
        except (NotImplementedError, RuntimeError):
            pass
    return await flight.run()


def handler(args) -> int:
    if args.rig or args.reference is not None or args.thrust is not None:
        return rig_handler(args)
    fault = fault_injection.from_args(args)     # ConfigError before anything runs
    cfg = settings_from_args(args)
    params, controller, trajectory, duration = build_parts(cfg)
    if cfg["link"]["signing_key_file"]:
        from ..signing import read_key_file

        read_key_file(cfg["link"]["signing_key_file"], "link.signing_key_file")   # a bad key: exit 2 before anything
    log_dir = make_log_dir(cfg["log"]["dir"])
    return fly(cfg, params, controller, trajectory, duration, log_dir, quiet=args.quiet, fault=fault)


def rig_handler(args, out=sys.stdout) -> int:
    """``companion fly --rig``: attitude only on the stand (flight_rig.py)."""
    import math

    from ..rig_reference import load_rig_reference
    from ..vehicle import load_vehicle
    from .flight_rig import RigFlight, evaluate_rig_log, format_rig_table
    from .status import StatusView

    if not args.rig:
        raise ConfigError("command line", "--rig", "--reference and --thrust are for --rig flights")
    if getattr(args, "test_fault", None) is not None:
        raise ConfigError("command line", fault_injection.OPTION, "no injected faults on the rig")
    if args.trajectory or args.scenario:
        raise ConfigError("command line", "--rig", "a rig flight has no trajectory (attitude only): drop "
                          "--trajectory/--scenario, give --reference FILE or fly the sticks")
    if args.thrust is not None and not (math.isfinite(args.thrust) and 0.0 <= args.thrust <= 1.0):
        raise ConfigError("command line", "--thrust", f"must be in 0..1, got {args.thrust}")
    cfg = settings_from_args(args)
    cc = cfg["controller"]
    if cc["output"] not in ("rates", "actuators"):
        raise ConfigError("command line", "--output", f"the rig flies the inner NDI-FTSMC loop, whose output is "
                          f"body rates (PX4 >= 1.14) or actuators (the bridge), not {cc['output']!r}")
    params = load_vehicle(cc["vehicle"])
    controller = make_controller(cc["name"], params, cc["gains"], cc["output"])
    if not hasattr(controller, "update_attitude"):
        raise ConfigError("command line", "--controller", f"{cc['name']} has no attitude-only loop "
                          f"(update_attitude); the rig flies ndi_ftsmc")
    reference = load_rig_reference(args.reference) if args.reference else None
    duration = args.duration if args.duration is not None else (
        reference.duration_s + 1.0 if reference is not None else 60.0)
    if not (math.isfinite(duration) and duration > 0):
        raise ConfigError("command line", "--duration", f"must be > 0 s, got {duration}")
    log_dir = make_log_dir(cfg["log"]["dir"])
    (log_dir / "config.json").write_text(jsonio.dumps({"format": CONFIG_FORMAT, "rig": True, **cfg}, indent=2) + "\n")
    view = StatusView(quiet=args.quiet)
    flight = RigFlight(cfg, controller, duration, log_dir, reference=reference, thrust_norm=args.thrust,
                       status=view, vehicle_params=params)
    print(f"companion: logging to {log_dir}", file=sys.stderr)
    try:
        code = asyncio.run(_run(flight))
    finally:
        view.close()
    summary = flight.summary()
    (log_dir / "summary.json").write_text(jsonio.dumps({"format": SUMMARY_FORMAT, **summary}, indent=2) + "\n")
    print(f"companion: {summary['end_reason'] or summary['final_phase']} (exit {code}); loop "
          f"{summary['loop']['commanded_cycles']} cycles, misses {summary['loop']['deadline_misses']}", file=sys.stderr)
    try:
        truth = cfg["log"]["truth"]
        if truth and not Path(truth).exists():
            print(f"companion: truth log {truth} not there yet (the bridge writes it when it stops): "
                  f"companion plot {log_dir} --truth {truth}", file=sys.stderr)
            truth = None
        plots = plots_wanted(cfg["log"]["plots"])
        m = evaluate_rig_log(log_dir, plots=plots, truth=truth)
        print(format_rig_table(m), file=out)
        print(f"companion: rig metrics {log_dir / 'rig_metrics.json'}"
              + (f", plot {log_dir / 'rig_attitude.png'}" if plots else ""), file=out)
    except Exception as exc:   # noqa: BLE001 - the flight is over; a plotting problem must not hide it
        print(f"companion: could not evaluate the rig log: {type(exc).__name__}: {exc}", file=sys.stderr)
    return code


def plots_wanted(configured: bool) -> bool:
    """The end-of-flight figures if the config asks for them and matplotlib is installed (the
    [plot] extra; a companion computer installs without it): else one line says why they are
    skipped. The flight, its logs, metrics and exit code are the same either way."""
    from ..extras import DISTRIBUTION, have

    if configured and not have("matplotlib"):
        print(f"companion: plots skipped: matplotlib is not installed (pip install '{DISTRIBUTION}[plot]'; "
              f"--no-plots or log.plots: false to skip them quietly)", file=sys.stderr)
        return False
    return bool(configured)


def fly(cfg, params, controller, trajectory, duration, log_dir: Path, quiet: bool = False,
        out=sys.stdout, fault: fault_injection.InjectedFault | None = None) -> int:
    from .flight import Flight
    from .status import StatusView

    (log_dir / "config.json").write_text(jsonio.dumps({"format": CONFIG_FORMAT, **cfg}, indent=2) + "\n")
    view = StatusView(quiet=quiet)
    flight = Flight(cfg, controller, trajectory, duration, log_dir, status=view, vehicle_params=params,
                    fault=fault)
    print(f"companion: logging to {log_dir}", file=sys.stderr)
    try:
        code = asyncio.run(_run(flight))
    finally:
        view.close()
    summary = flight.summary()
    (log_dir / "summary.json").write_text(jsonio.dumps({"format": SUMMARY_FORMAT, **summary}, indent=2) + "\n")
    print(f"companion: {summary['end_reason'] or summary['final_phase']} (exit {code}); loop "
          f"{summary['loop']['commanded_cycles']} cycles, cycle p99 {summary['loop']['cycle_us_p99']:.0f} us, "
          f"misses {summary['loop']['deadline_misses']}", file=sys.stderr)
    from .signals import has_signal_log

    if has_signal_log(log_dir) and not cfg["log"]["evaluate"]:
        print(f"companion: log not evaluated (log.evaluate false): companion plot {log_dir}", file=out)
    elif has_signal_log(log_dir):
        from .evaluation import evaluate_in_child

        plots = plots_wanted(cfg["log"]["plots"])
        if evaluate_in_child(log_dir, cfg["log"]["truth"], plots, out):
            print(f"companion: metrics {log_dir / 'metrics.json'}"
                  + (f", plots in {log_dir}" if plots else ""), file=out)
    return code
