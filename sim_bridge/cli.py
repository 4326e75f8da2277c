"""`sim-bridge` command line. Each subcommand lives in its own module, which provides
``register(subparsers)``; add a module to SUBCOMMAND_MODULES to add a subcommand."""

from __future__ import annotations

import argparse
import importlib
import sys

from companion.config import EXIT_CONFIG_ERROR, ConfigError

SUBCOMMAND_MODULES: list[str] = [
    "sim_bridge.evaluate",
    "sim_bridge.bridge.cli",
]


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="sim-bridge", description="Simulated F450 and HIL bridge that emulates a PX4 Pixhawk over MAVLink")
    sub = parser.add_subparsers(dest="command", required=True)
    for name in SUBCOMMAND_MODULES:
        importlib.import_module(name).register(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"sim-bridge: configuration error: {exc}", file=sys.stderr)
        return EXIT_CONFIG_ERROR


if __name__ == "__main__":
    sys.exit(main())
