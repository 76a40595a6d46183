"""A heartbeat file a node's loop touches, and the check a container health check runs on it.

A container health check runs in a process of its own, so it cannot look into the node's
loop; it can look at a file the loop keeps touching. The node touches the file at most every
:data:`BEAT_INTERVAL_S` (a ``monotonic()`` read per call, a syscall twice a second), and
removes it when the loop ends. ``python -m etcs_common.heartbeat`` exits 0 while the file is
younger than ``--max-age``, 1 otherwise, with one line saying why. A stopped loop (a hung
bus, a deadlock, a SIGSTOP) therefore turns the container unhealthy within ``--max-age``
plus the check's interval, and a loop that has not started yet is unhealthy too.

Standard library only: the health check starts in well under 0.1 s.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

#: The environment variable naming the heartbeat file, read by every node and by the check
#: (the container image sets it once, so the node and its health check agree).
HEARTBEAT_ENV = "ETCS_HEARTBEAT"
#: How often the loop touches the file, at most.
BEAT_INTERVAL_S = 0.5
#: The check's default age limit: a few beats, and more than a lock-step period's longest wait (1 s).
DEFAULT_MAX_AGE_S = 5.0


class Heartbeat:
    """Touches ``path`` every :data:`BEAT_INTERVAL_S` while :meth:`beat` keeps being called.

    ``clock`` is ``time.monotonic`` unless a test gives its own.
    """

    def __init__(self, path: Path, *, interval_s: float = BEAT_INTERVAL_S,
                 clock: Callable[[], float] = time.monotonic) -> None:  # fmt: skip
        self.path = path
        self.interval_s = interval_s
        self._clock = clock
        self._next = -float("inf")
        self.beats = 0

    def beat(self) -> None:
        now = self._clock()
        if now < self._next:
            return
        self._next = now + self.interval_s
        try:
            try:
                os.utime(self.path)  # the file is there: a touch is the beat (one syscall, atomic)
            except FileNotFoundError:
                self._create()
        except OSError:
            return  # a health check that cannot be fed must not stop the node
        self.beats += 1

    def _create(self) -> None:
        """The file with this process's pid, whole or not at all (a reader never sees it empty)."""
        partial = self.path.with_name(f".{self.path.name}.{os.getpid()}.tmp")
        try:
            partial.write_text(f"{os.getpid()}\n", encoding="ascii")
            partial.replace(self.path)
        finally:
            with contextlib.suppress(OSError):
                partial.unlink(missing_ok=True)

    def close(self) -> None:
        """The loop has ended: remove the file, so the check no longer says the loop is alive."""
        with contextlib.suppress(OSError):
            self.path.unlink()


def heartbeat_from(path: Path | None) -> Heartbeat | None:
    """The heartbeat a command writes: ``path`` (its ``--heartbeat`` flag), else ``$ETCS_HEARTBEAT``, else none."""
    if path is None:
        env = os.environ.get(HEARTBEAT_ENV)
        path = Path(env) if env else None
    return Heartbeat(path) if path is not None else None


def add_heartbeat_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--heartbeat", type=Path, default=None, metavar="FILE",
        help=f"touch FILE while the loop runs, for a container health check (default: ${HEARTBEAT_ENV}, if set)",
    )  # fmt: skip


def check(path: Path, max_age_s: float, *, now: float | None = None) -> tuple[bool, str]:
    """Whether ``path`` was touched within ``max_age_s`` (wall clock, as the file's mtime), and why not."""
    try:
        mtime = path.stat().st_mtime
    except FileNotFoundError:
        return False, f"no heartbeat at {path}: the loop has not started, or it has ended"
    except OSError as exc:
        return False, f"cannot read the heartbeat {path}: {exc.strerror or exc}"
    age = (time.time() if now is None else now) - mtime
    if age > max_age_s:
        return False, f"the heartbeat {path} is {age:.1f} s old (at most {max_age_s:g} s): the loop has stopped"
    return True, f"the heartbeat {path} is {max(age, 0.0):.1f} s old"


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m etcs_common.heartbeat",
        description="Exit 0 while a node's heartbeat file is fresh, 1 otherwise (a container health check).",
    )
    parser.add_argument(
        "file", nargs="?", type=Path, default=None, help=f"the heartbeat file (default: ${HEARTBEAT_ENV})"
    )
    parser.add_argument(
        "--max-age", type=float, default=DEFAULT_MAX_AGE_S, metavar="S",
        help=f"the oldest heartbeat that still counts as alive, in seconds (default {DEFAULT_MAX_AGE_S:g})",
    )  # fmt: skip
    args = parser.parse_args(argv)
    path = args.file or (Path(os.environ[HEARTBEAT_ENV]) if os.environ.get(HEARTBEAT_ENV) else None)
    if path is None:
        print(f"heartbeat: no file given and ${HEARTBEAT_ENV} is not set", file=sys.stderr)
        return 2
    if not args.max_age > 0:
        print(f"heartbeat: --max-age must be > 0, but got {args.max_age:g}", file=sys.stderr)
        return 2
    alive, why = check(path, args.max_age)
    print(why, file=sys.stdout if alive else sys.stderr)
    return 0 if alive else 1


if __name__ == "__main__":
    raise SystemExit(main())
