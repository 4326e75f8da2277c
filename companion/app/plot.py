"""``companion plot LOGDIR``: any companion flight log → paper-style plots, the MSE table, metrics.json
(a ``fly --rig`` log: the attitude MSE table, rig_metrics.json and the Figure 15 plot; with
``--truth`` against the bridge's truth too)."""

from __future__ import annotations

import sys
from pathlib import Path

from ..config import ConfigError


def register(subparsers) -> None:
    p = subparsers.add_parser("plot", help="turn a companion flight log into plots, the MSE table and metrics.json")
    p.add_argument("log_dir", help="a directory written by `companion fly` (holds signals.csv)")
    p.add_argument("--truth", default=None,
                   help="the bridge's truth log for the honest metric (default: the one the flight was given)")
    p.add_argument("--no-plots", action="store_true")
    p.set_defaults(func=handler)


def handler(args) -> int:
    from .evaluation import evaluate_log_dir, print_table

    d = Path(args.log_dir)
    if not (d / "signals.csv").exists():
        raise ConfigError(d, None, "not a companion log directory (no signals.csv)")
    if args.truth is not None and not Path(args.truth).exists():
        raise ConfigError(args.truth, None, "truth log not found")
    if not args.no_plots:
        from ..extras import require

        require("plotting", "plot", "matplotlib", hint="or --no-plots for the MSE table and metrics.json alone")
    if _is_rig_log(d):
        from .flight_rig import evaluate_rig_log, format_rig_table

        try:
            m = evaluate_rig_log(d, plots=not args.no_plots, truth=args.truth)
        except ValueError as exc:
            raise ConfigError(args.truth or d, None, str(exc)) from None
        print(format_rig_table(m))
        print(f"metrics: {d / 'rig_metrics.json'}")
        if not args.no_plots:
            print(f"plot: {d / 'rig_attitude.png'}")
        return 0
    metrics = evaluate_log_dir(d, truth=args.truth, plots=not args.no_plots)
    print_table(metrics, sys.stdout)
    print(f"metrics: {d / 'metrics.json'}")
    for p in metrics.get("plots", []):
        print(f"plot: {p}")
    return 0


def _is_rig_log(d: Path) -> bool:
    """A ``companion fly --rig`` log (its config.json says rig: true)."""
    import json

    try:
        return bool(json.loads((d / "config.json").read_text()).get("rig"))
    except (OSError, ValueError, AttributeError):
        return False
