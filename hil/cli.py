"""``etcs-hil``: every subcommand in a module of its own, registered the way cantools registers its own.

Each module (:data:`COMMANDS`) has ``add_parser(subparsers)`` and ``run(args) -> exit code``;
``main`` holds no per-command branch. Imports at the top of those modules stay light (the
standard library and :mod:`etcs_common.cli`): numpy, cantools, python-can and matplotlib
take a second or more to import, and the signal handlers must be in place before that (see
:func:`etcs_common.cli.run_cli`).
"""

from __future__ import annotations

import argparse
import importlib
from collections.abc import Sequence

from etcs_common.cli import run_cli
from hil.run_cmd import private_multicast_group  # importable from here, as the tests and the docs use it

__all__ = ["COMMANDS", "main", "private_multicast_group"]

PROG = "etcs-hil"

#: The subcommands, in the order ``--help`` lists them, and the module of each.
COMMANDS = {
    "run": "hil.run_cmd", "simulate": "hil.simulate_cmd", "report": "hil.logreport", "replay": "hil.replay",
    "resim": "hil.resim", "diff": "hil.diff", "record": "hil.record", "mapping": "hil.mapping_cmd",
    "sweep": "hil.sweep", "test": "hil.commands.test", "doctor": "hil.doctor",
}  # fmt: skip


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Electronic throttle HIL: close the loop between the emulated throttle body and a controller.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="{" + ",".join(COMMANDS) + "}")
    for module in COMMANDS.values():
        importlib.import_module(module).add_parser(sub)
    return parser


def _body(args: argparse.Namespace) -> int:
    return int(importlib.import_module(COMMANDS[args.command]).run(args))


def main(argv: Sequence[str] | None = None) -> int:
    return run_cli(_body, _parser, argv, prog=PROG)


if __name__ == "__main__":
    raise SystemExit(main())
