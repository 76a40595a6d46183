"""``etcs-hil mapping check [FILE]``: validate a bus mapping against its DBC and print the layout it gives.

Every problem is reported at once, each naming the file and the key (exit 2); a good
mapping prints one row per signal: the message (ID, standard/extended, classic/FD, length,
cycle time, protection), the signal's bits as the DBC gives them, the quantity it carries,
the conversion, and its resolution in the quantity's unit.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from dbc.mapping import Binding, BusMapping, MappedMessage


def add_parser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    help_text = "check a bus mapping (your firmware's DBC) and print the layout it gives"
    p = sub.add_parser("mapping", help=help_text, description=help_text)
    actions = p.add_subparsers(dest="mapping_command", required=True, metavar="{check}")
    check = actions.add_parser("check", help="validate a mapping file against its DBC; print the layout")
    check.add_argument("file", type=Path, nargs="?", default=None,
                       help="the mapping YAML (default: the built-in contract's, dbc/etcs.yaml)")  # fmt: skip
    check.add_argument(
        "--partial", action="store_true",
        help="a layout that carries only some quantities (e.g. the angle onto a car's bus): do not require "
        "the angle and the voltage request",
    )  # fmt: skip


def run(args: argparse.Namespace) -> int:
    from dbc.mapping import REQUIRED, builtin_mapping_path, load_mapping

    path = args.file if args.file is not None else builtin_mapping_path()
    mapping = load_mapping(path, require=() if args.partial else REQUIRED)
    print(layout_table(mapping))
    return 0


def layout_table(mapping: BusMapping) -> str:
    header = ("message", "ID", "frame", "bytes", "cycle", "protection", "signal", "bits", "quantity", "conversion",
              "LSB")  # fmt: skip
    rows: list[tuple[str, ...]] = [header]
    for message in mapping.messages:
        first = True
        for binding in message.bindings:
            rows.append((*(_message_cells(message) if first else ("",) * 6), *_binding_cells(message, binding)))
            first = False
        for signal_name, value in message.constants.items():
            rows.append((*(_message_cells(message) if first else ("",) * 6), signal_name,
                         _bits(message, signal_name), "(constant)", f"{value:g}", ""))  # fmt: skip
            first = False
    widths = [max(len(row[i]) for row in rows) for i in range(len(header))]
    lines = ["  ".join(cell.ljust(width) for cell, width in zip(row, widths, strict=True)).rstrip() for row in rows]
    lines.insert(1, "  ".join("-" * width for width in widths))
    title = f"{mapping.path} -> {mapping.dbc_path.name}: {len(mapping.messages)} messages, " \
        f"{len(mapping.quantities)} quantities"  # fmt: skip
    note = [f"note: the DBC loads only leniently ({mapping.dbc_note}); the mapped messages were checked for "
            "overlaps among the signals written"] if mapping.dbc_note else []  # fmt: skip
    return "\n".join([title, *note, *lines])


def _message_cells(message: MappedMessage) -> tuple[str, ...]:
    ident = f"0x{message.frame_id:08X}" if message.is_extended else f"0x{message.frame_id:03X}"
    frame = ("ext" if message.is_extended else "std") + (" FD" if message.is_fd else "")
    cycle = f"{message.cycle_ms:g} ms" if message.cycle_ms is not None else "-"
    protected = f" ({', '.join(message.protected_signals)})" if message.protected_signals else ""
    return message.name, ident, frame, str(message.length), cycle, message.protection.kind + protected


def _bits(message: MappedMessage, signal_name: str) -> str:
    signal = message.message.get_signal_by_name(signal_name)
    order = "1" if signal.byte_order == "little_endian" else "0"
    return f"{signal.start}|{signal.length}@{order}{'-' if signal.is_signed else '+'}"


def _binding_cells(message: MappedMessage, binding: Binding) -> tuple[str, ...]:
    from dbc.mapping import QUANTITIES, DutyCycle, Linear, PercentOpen

    conversion = binding.conversion
    signal = message.message.get_signal_by_name(binding.signal)
    quantity = QUANTITIES[binding.quantity]
    if isinstance(conversion, Linear):
        text = "identity" if (conversion.scale, conversion.offset) == (1.0, 0.0) else \
            f"x {conversion.scale:g} + {conversion.offset:g}"  # fmt: skip
        per_unit = abs(conversion.scale)
    elif isinstance(conversion, PercentOpen):
        text = f"% open {conversion.closed_rad:g}..{conversion.open_rad:g} rad"
        per_unit = 100.0 / abs(conversion.open_rad - conversion.closed_rad)
    else:
        assert isinstance(conversion, DutyCycle)
        direction = f", direction {conversion.direction_signal}" if conversion.direction_signal else ", signed"
        text = f"duty of {conversion.supply_v:g} V (full scale {conversion.full_scale:g}){direction}"
        per_unit = conversion.full_scale / conversion.supply_v
    mux = f" [mux {binding.multiplexer}]" if binding.multiplexer is not None else ""
    lsb = f"{abs(signal.scale) / per_unit:.3g} {quantity.unit}"
    return binding.signal + mux, _bits(message, binding.signal), binding.quantity, text, lsb
