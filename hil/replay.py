"""Placeholder until its issue lands: `etcs-hil replay` (see hil/cli.py _LOG_COMMANDS)."""

from __future__ import annotations

import argparse
from typing import Any


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    return subparsers.add_parser("replay", help="(not built yet)")


def run(args: argparse.Namespace) -> int:
    raise NotImplementedError
