"""``companion plot LOGDIR``: any companion flight log → paper-style plots, the MSE table, metrics.json."""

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
    metrics = evaluate_log_dir(d, truth=args.truth, plots=not args.no_plots)
    print_table(metrics, sys.stdout)
    print(f"metrics: {d / 'metrics.json'}")
    for p in metrics.get("plots", []):
        print(f"plot: {p}")
    return 0
