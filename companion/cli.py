"""`companion` command line. Each subcommand lives in its own module, which provides
``register(subparsers)``; add a module to SUBCOMMAND_MODULES to add a subcommand.
:func:`run_cli` is shared with `sim-bridge` (sim_bridge/cli.py)."""

from __future__ import annotations

import argparse
import importlib
import sys
from typing import Callable

from .config import EXIT_CONFIG_ERROR, ConfigError
from .extras import MissingExtra

SUBCOMMAND_MODULES: list[str] = [
    "companion.app.fly",
    "companion.app.plot",
    "companion.app.params",
]


def run_cli(prog: str, description: str, modules: list[str], argv: list[str] | None,
            check: Callable[[argparse.Namespace], None] | None = None) -> int:
    """Parse ``argv`` with the subcommands of ``modules`` and run one; a ConfigError, or a
    missing extra (companion/extras.py), becomes one line on stderr and exit code 2.
    ``check(args)``, if given, runs first (sim-bridge's: is the command's extra installed)."""
    parser = argparse.ArgumentParser(prog=prog, description=description)
    sub = parser.add_subparsers(dest="command", required=True)
    for name in modules:
        importlib.import_module(name).register(sub)
    args = parser.parse_args(argv)
    try:
        if check is not None:
            check(args)
        return int(args.func(args) or 0)
    except ConfigError as exc:
        print(f"{prog}: configuration error: {exc}", file=sys.stderr)
        return EXIT_CONFIG_ERROR
    except MissingExtra as exc:
        # nothing ran (the commands check before they start); 2 as for a bad configuration, so
        # that systemd's RestartPreventExitStatus does not restart it in a loop
        print(f"{prog} {args.command}: {exc}", file=sys.stderr)
        return EXIT_CONFIG_ERROR


def main(argv: list[str] | None = None) -> int:
    return run_cli("companion", "MLNN-observer NDI-FTSMC companion flight stack for PX4", SUBCOMMAND_MODULES, argv)


if __name__ == "__main__":
    sys.exit(main())
