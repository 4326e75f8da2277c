"""`sim-bridge` command line. Each subcommand lives in its own module, which provides
``register(subparsers)``; add a module to SUBCOMMAND_MODULES to add a subcommand."""

from __future__ import annotations

import sys

from companion.cli import run_cli

SUBCOMMAND_MODULES: list[str] = [
    "sim_bridge.evaluate",
    "sim_bridge.bridge.cli",
    "sim_bridge.training.cli",
    "sim_bridge.demo",
    "sim_bridge.faultlink",
    "sim_bridge.tuning",
]


def main(argv: list[str] | None = None) -> int:
    return run_cli("sim-bridge", "Simulated F450 and HIL bridge that emulates a PX4 Pixhawk over MAVLink",
                   SUBCOMMAND_MODULES, argv)


if __name__ == "__main__":
    sys.exit(main())
