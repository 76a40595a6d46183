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
import sys
from collections.abc import Sequence

from etcs_common.cli import project_version, run_cli

__all__ = ["COMMANDS", "main"]

PROG = "etcs-hil"

#: The subcommands, in the order ``--help`` lists them, and the module of each.
COMMANDS = {
    "run": "hil.commands.run",
    "simulate": "hil.commands.simulate",
    "report": "hil.commands.report",
    "replay": "hil.commands.replay",
    "resim": "hil.commands.resim",
    "diff": "hil.commands.diff",
    "record": "hil.commands.record",
    "monitor": "hil.commands.monitor",
    "mapping": "hil.commands.mapping",
    "sweep": "hil.commands.sweep",
    "test": "hil.commands.test",
    "doctor": "hil.commands.doctor",
}


def _parser(only: str | None = None) -> argparse.ArgumentParser:
    """The whole command line; with ``only``, that one subcommand's parser and no other.

    A command line that names its subcommand parses the same either way (tests/test_cli.py), and
    importing the other eleven modules to build their parsers took about 0.1 s of every command.
    """
    parser = argparse.ArgumentParser(
        prog=PROG,
        description="Electronic throttle HIL: close the loop between the emulated throttle body and a controller.",
    )
    sub = parser.add_subparsers(dest="command", required=True, metavar="{" + ",".join(COMMANDS) + "}")
    for name, module in COMMANDS.items():
        if only is None or name == only:
            importlib.import_module(module).add_parser(sub)
    return parser


def _body(args: argparse.Namespace) -> int:
    return int(importlib.import_module(COMMANDS[args.command]).run(args))


def main(argv: Sequence[str] | None = None) -> int:
    tokens = sys.argv[1:] if argv is None else argv
    if _first_token(tokens) == "--version":
        print(f"{PROG} {project_version()}")  # what argparse's version action prints, without building every parser
        return 0
    command = _command_of(tokens)
    return run_cli(_body, lambda: _parser(command), argv, prog=PROG)


def _first_token(argv: Sequence[str]) -> str | None:
    """What argparse acts on first: the first token past ``--debug``, the top level's only other flag."""
    return next((token for token in argv if token != "--debug"), None)


def _command_of(argv: Sequence[str]) -> str | None:
    """The subcommand ``argv`` names, if its first token past ``--debug`` is one; else None (build them all)."""
    first = _first_token(argv)
    return first if first in COMMANDS else None


if __name__ == "__main__":
    raise SystemExit(main())
