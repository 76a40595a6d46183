"""The emulated electronic throttle body: plant model, scenario player and bus node."""

from typing import Literal, get_args

#: The clocks a node runs on. Here, not in :mod:`emulator.runner`, so that building the command
#: line's parsers does not import python-can, cantools and numpy (about 0.35 s).
ClockKind = Literal["lockstep", "realtime"]
CLOCKS: tuple[str, ...] = get_args(ClockKind)
