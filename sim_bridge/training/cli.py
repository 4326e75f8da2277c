"""``sim-bridge train-observer``: pre-train the observer network offline (torch) and save it.

    sim-bridge train-observer --scenario nominal --scenario case_c --duration 60 \\
        --controller cascaded_pid --controller ndi_ftsmc_gyro --variant mlnn --epochs 40 \\
        --out models/mlnn_f450.npz
"""

from __future__ import annotations

import argparse
import datetime as _dt
import sys

from companion.config import ConfigError
from companion.estimation.model_io import VARIANTS, load_model, save_model
from companion.vehicle import load_vehicle


def register(subparsers) -> None:
    p = subparsers.add_parser("train-observer", help="pre-train the MLNN / single-layer observer network (torch)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--scenario", action="append", default=None, metavar="NAME",
                   help="scenario to fly for data (repeatable; default nominal, case_a, case_b, case_c)")
    p.add_argument("--controller", action="append", default=None, metavar="NAME",
                   help="controller that flies the data flights (repeatable; default cascaded_pid and "
                        "ndi_ftsmc_gyro, the NDI-FTSMC on the gyro); any name of companion.control.registry")
    p.add_argument("--duration", type=float, default=None, metavar="S",
                   help="override each flight's duration [s] (default: the scenario's)")
    p.add_argument("--seeds", type=int, default=2, metavar="K",
                   help="flights per scenario, seeds offset 0..K-1 (default 2)")
    p.add_argument("--excitation", type=float, default=0.04, metavar="F",
                   help="band-limited random normalised torque added to the baseline's setpoints (default 0.04)")
    p.add_argument("--settle", type=float, default=0.5, metavar="S",
                   help="seconds after each lift-off left out of the flight data (default 0.5)")
    p.add_argument("--synthetic-excitation", type=float, default=0.5, metavar="F",
                   help="random torque of the synthetic data, fraction of the maximum (default 0.5)")
    p.add_argument("--synthetic", type=float, default=60.0, metavar="S",
                   help="seconds of rotational rigid-body data (rich excitation) to mix in; 0 = none (default 60)")
    p.add_argument("--no-runner", action="store_true",
                   help="use the synthetic rigid-body data only (no closed-loop flights)")
    p.add_argument("--epochs", type=int, default=40, metavar="N")
    p.add_argument("--lr", type=float, default=1e-2, help="Adam learning rate (cosine-annealed)")
    p.add_argument("--batch-size", type=int, default=128)
    p.add_argument("--seed", type=int, default=0, help="torch / shuffling seed")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads (default 1)")
    p.add_argument("--variant", choices=sorted(VARIANTS), default="mlnn")
    p.add_argument("--vehicle", default="f450", help="vehicle file or name (default f450)")
    p.add_argument("--out", required=True, metavar="PATH.npz")
    p.set_defaults(func=run)


def _check(args) -> None:
    if args.epochs < 1 or args.epochs > 100000:
        raise ConfigError("command line", "--epochs", f"{args.epochs} is out of range; allowed [1, 100000]")
    if args.duration is not None and not (0.5 <= args.duration <= 3600):
        raise ConfigError("command line", "--duration", f"{args.duration} is out of range; allowed [0.5, 3600]")
    if args.seeds < 1 or args.seeds > 100:
        raise ConfigError("command line", "--seeds", f"{args.seeds} is out of range; allowed [1, 100]")
    if not (0.0 <= args.excitation <= 0.5):
        raise ConfigError("command line", "--excitation", f"{args.excitation} is out of range; allowed [0, 0.5]")
    if not (0.0 <= args.settle <= 10.0):
        raise ConfigError("command line", "--settle", f"{args.settle} is out of range; allowed [0, 10]")
    if not (0.0 <= args.synthetic_excitation <= 2.0):
        raise ConfigError("command line", "--synthetic-excitation",
                          f"{args.synthetic_excitation} is out of range; allowed [0, 2]")
    if not (0.0 <= args.synthetic <= 3600):
        raise ConfigError("command line", "--synthetic", f"{args.synthetic} is out of range; allowed [0, 3600]")
    if args.no_runner and args.synthetic <= 0:
        raise ConfigError("command line", "--synthetic", "with --no-runner the synthetic data must be > 0 s")
    if not (0 < args.lr < 1):
        raise ConfigError("command line", "--lr", f"{args.lr} is out of range; allowed (0, 1)")
    if not str(args.out).endswith(".npz"):
        raise ConfigError("command line", "--out", f"{args.out!r} must end in .npz")


def run(args) -> int:
    _check(args)
    from companion.extras import require

    require("training", "train", "torch")    # (sim-bridge's CLI checks first; this for direct callers)
    from .dataset import runner_flight_dataset, synthetic_dataset
    from companion.estimation.training import Dataset, train_network
    from companion.progress import Progress

    vehicle = load_vehicle(args.vehicle)
    scenarios = [] if args.no_runner else (args.scenario or ["nominal", "case_a", "case_b", "case_c"])
    controllers = [] if args.no_runner else (args.controller or ["cascaded_pid", "ndi_ftsmc_gyro"])
    if not args.no_runner:
        from ..scenario import load_scenario

        from .dataset import controller_names
        for name in scenarios:
            load_scenario(name)          # bad names are ConfigErrors before anything runs
        known = controller_names()
        for name in controllers:
            if name not in known:
                raise ConfigError("command line", "--controller", f"{name!r} unknown; one of {', '.join(known)}")
    parts, flights = [], []
    jobs = [(s, c, k) for s in scenarios for c in controllers for k in range(args.seeds)]
    # the data (flights, then the synthetic part) and the epochs: done/total, elapsed, ETA on
    # a terminal only (companion/progress.py)
    with Progress(len(jobs) + (args.synthetic > 0), "train-observer: data", unit="parts") as bar:
        for name, ctrl, k in jobs:
            bar.set_note(f"{name} {ctrl} seed+{k}")
            ds, info = runner_flight_dataset(name, vehicle, duration_s=args.duration, seed=k,
                                             excitation=args.excitation, controller=ctrl, settle_s=args.settle)
            parts.append(ds)
            flights.append(info)
            bar.update()
        if args.synthetic > 0:
            bar.set_note(f"synthetic rigid-body data, {args.synthetic:g} s")
            ds, info = synthetic_dataset(vehicle, duration_s=args.synthetic, seed=1000 + args.seed,
                                         excitation=args.synthetic_excitation)
            parts.append(ds)
            flights.append(info)
            bar.update()
    data = Dataset.concat(parts)
    print(f"train-observer: {len(data)} rows; training {args.variant} for {args.epochs} epochs", file=sys.stderr)
    with Progress(args.epochs, "train-observer: training", unit="epochs") as bar:
        net, report = train_network(data, args.variant, epochs=args.epochs, seed=args.seed, lr=args.lr,
                                    batch_size=args.batch_size, threads=args.threads,
                                    progress=lambda ep, n, tr, va: bar.set(ep, note=f"train {tr:.4g}, val {va:.4g}"))
    meta = {
        "created_utc": _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%dT%H:%M:%SZ"),
        "command": "sim-bridge " + " ".join(sys.argv[1:]) if sys.argv[0].endswith("sim-bridge") else None,
        "vehicle": vehicle.name,
        "scenarios": scenarios,
        "controllers": controllers,
        "flights": flights,
        "training": report,
    }
    out = save_model(args.out, net, args.variant, vehicle.motor_time_constant_s, meta)
    load_model(out)   # what we wrote must load strictly
    rmse = ", ".join(f"{v:.3g}" for v in report["val_rmse_rad_s2"])
    print(f"wrote {out}: {args.variant} {list(net.sizes)}, {len(data)} rows, validation RMSE of G "
          f"[{rmse}] rad/s^2 (target std {', '.join(f'{v:.3g}' for v in report['target_std_rad_s2'])}), "
          f"{report['seconds']:.1f} s training")
    return 0
