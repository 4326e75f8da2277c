"""`sim-bridge` command line. Each subcommand lives in its own module, which provides
``register(subparsers)``; add a module to SUBCOMMAND_MODULES to add a subcommand."""

from __future__ import annotations

import sys

from companion.cli import run_cli
from companion.extras import require

SUBCOMMAND_MODULES: list[str] = [
    "sim_bridge.evaluate",
    "sim_bridge.bridge.cli",
    "sim_bridge.bridge.hil",
    "sim_bridge.px4_session",
    "sim_bridge.px4_matrix",
    "sim_bridge.training.cli",
    "sim_bridge.demo",
    "sim_bridge.faultlink",
    "sim_bridge.dds_relay",
    "sim_bridge.tuning.cli",
]

#: what a command needs beyond the core install, and the extra that brings it
#: (pyproject.toml; companion/extras.py): command -> (what, extra, modules, the option that
#: makes it unnecessary). `run`, `hil`, `faultlink` need nothing more: a bare install flies.
NEEDS: dict[str, tuple[str, str, tuple[str, ...], str | None]] = {
    "evaluate": ("plotting", "sim", ("matplotlib",), "no_plots"),
    "demo": ("plotting", "sim", ("matplotlib",), None),
    "px4-session": ("plotting", "sim", ("matplotlib",), "no_plots"),
    "px4-log": ("reading PX4's ULog", "sim", ("pyulog",), None),
    "tune": ("the tuner", "tune", ("optuna", "matplotlib"), None),
    "train-observer": ("training", "train", ("torch",), None),
    "dds-relay": ("PX4's uXRCE-DDS topics", "dds", ("cyclonedds",), None),
}


def check_extras(args) -> None:
    """Stop before anything runs if the command's extra is missing (one line, exit 2)."""
    need = NEEDS.get(args.command)
    if need is None:
        return
    what, extra, modules, unless = need
    if unless is not None and getattr(args, unless, False):
        return
    hint = f"or --{unless.replace('_', '-')}" if unless else ""
    require(what, extra, *modules, hint=hint)
    if args.command == "px4-log" and not args.no_plots:
        require("plotting", "sim", "matplotlib", hint="or --no-plots")
    if args.command == "tune" and str(getattr(args, "storage", None) or "").startswith("postgresql"):
        # SQLAlchemy's driver for postgresql:// URLs, found only when the storage opens
        require("a PostgreSQL study", "tune", "psycopg")


def main(argv: list[str] | None = None) -> int:
    return run_cli("sim-bridge", "Simulated F450 and HIL bridge that emulates a PX4 Pixhawk over MAVLink",
                   SUBCOMMAND_MODULES, argv, check=check_extras)


if __name__ == "__main__":
    sys.exit(main())
