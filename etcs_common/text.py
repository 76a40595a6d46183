"""User text made safe for a one-line message: control characters escaped, length capped.

Standard library only, and apart from :mod:`etcs_common.config` (which imports pyyaml): the
heartbeat's health check quotes paths too, and must start in well under 0.1 s.
"""

from __future__ import annotations

import sys
from pathlib import Path

#: How much of a user value an error line quotes, and of a file path.
QUOTE_CHARS = 40
PATH_CHARS = 100


def shorten(text: str, limit: int = QUOTE_CHARS, *, keep_tail: bool = False) -> str:
    """``text`` made safe for a one-line error: control characters escaped, at most ``limit`` chars + '…'.

    Paths keep their tail (the file name); values keep their head.
    """
    if len(text) > 4 * limit:  # never escape a megabyte to throw most of it away
        text = text[-4 * limit :] if keep_tail else text[: 4 * limit]
    safe = "".join(c if c.isprintable() else repr(c)[1:-1] for c in text)
    if len(safe) <= limit:
        return safe
    return "…" + safe[-(limit - 1) :] if keep_tail else safe[:limit] + "…"


def shorten_path(path: str | Path) -> str:
    return shorten(str(path), PATH_CHARS, keep_tail=True)


def program_name() -> str:
    """The command's name for a warning line: ``etcs-hil``, also under ``python -m hil``."""
    argv0 = Path(sys.argv[0]) if sys.argv and sys.argv[0] else Path("etcs")
    if argv0.name == "__main__.py":
        return {"hil": "etcs-hil", "emulator": "etcs-emulator", "controller": "etcs-controller"}.get(
            argv0.parent.name, argv0.parent.name
        )
    return argv0.name
