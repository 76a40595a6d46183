"""A progress line for long runs: tqdm on stderr when it is a terminal, nothing when piped, logged or quiet."""

from __future__ import annotations

import sys
from types import TracebackType
from typing import Any

#: A bar shows only once a run has taken this long: a short run prints nothing but its results.
DELAY_S = 1.0


class Progress:
    """Advance to an absolute count with :meth:`to`; the bar (if any) redraws at most ten times a second."""

    def __init__(self, total: int, *, unit: str, desc: str, enabled: bool = True) -> None:
        self._done = 0
        self._bar: Any = None
        if enabled and total > 0 and sys.stderr.isatty():
            from tqdm import tqdm

            self._bar = tqdm(total=total, unit=unit, desc=desc, file=sys.stderr, dynamic_ncols=True, delay=DELAY_S,
                             mininterval=0.1, leave=False)  # fmt: skip

    @property
    def shown(self) -> bool:
        return self._bar is not None

    def to(self, done: int) -> None:
        if self._bar is not None and done > self._done:
            self._bar.update(done - self._done)
            self._done = done

    def add(self, count: int) -> None:
        self.to(self._done + count)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None

    def __enter__(self) -> Progress:
        return self

    def __exit__(self, kind: type[BaseException] | None, error: BaseException | None, tb: TracebackType | None) -> None:
        self.close()
