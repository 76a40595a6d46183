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
import re
import stat
import sys
import time
from collections.abc import Callable, Sequence
from pathlib import Path

from etcs_common.files import replacing
from etcs_common.text import program_name, shorten_path

#: The environment variable naming the heartbeat file, read by every node and by the check
#: (the container image sets it once, so the node and its health check agree).
HEARTBEAT_ENV = "ETCS_HEARTBEAT"
#: How often the loop touches the file, at most.
BEAT_INTERVAL_S = 0.5
#: The check's default age limit: a few beats, and more than a lock-step period's longest wait (1 s).
DEFAULT_MAX_AGE_S = 5.0


#: What a heartbeat file holds: the pid of the process that made it (a stale one, left by a
#: killed process, is taken over; a file holding anything else is someone else's).
_HEARTBEAT_TEXT = re.compile(rb"[0-9]{1,10}\n")


class Heartbeat:
    """Touches ``path`` every :data:`BEAT_INTERVAL_S` while :meth:`beat` keeps being called.

    The file is this process's own: made new under an unpredictable name and renamed onto
    ``path`` (never written through a link planted there), touched only while it is still the
    file this process made, and removed at the end only if it is. An existing file at ``path``
    is taken over only if it is a heartbeat (a pid line, left by a killed node); anything else
    (a link, a folder, a file with other content) is left alone, with one warning, and the
    health check then says the loop is not alive.

    ``clock`` is ``time.monotonic`` unless a test gives its own.
    """

    def __init__(self, path: Path, *, interval_s: float = BEAT_INTERVAL_S,
                 clock: Callable[[], float] = time.monotonic) -> None:  # fmt: skip
        self.path = path
        self.interval_s = interval_s
        self._clock = clock
        self._next = -float("inf")
        self.beats = 0
        # The file this process made, held open: its inode cannot be freed and reused by another
        # file at the name while we compare (st_dev, st_ino).
        self._made: int | None = None
        self.refused: str | None = None  # why the file at ``path`` is not ours to touch

    def beat(self) -> None:
        now = self._clock()
        if now < self._next:
            return
        self._next = now + self.interval_s
        if self.refused is not None:
            return
        try:
            if self._is_ours():
                os.utime(self.path, follow_symlinks=False)  # still ours: a touch is the beat
            elif self._may_replace():
                self._create()
            else:
                return
        except OSError:
            return  # a health check that cannot be fed must not stop the node
        self.beats += 1

    def _is_ours(self) -> bool:
        if self._made is None:
            return False
        try:
            at_path, made = self.path.lstat(), os.fstat(self._made)
        except OSError:
            return False
        return (at_path.st_dev, at_path.st_ino) == (made.st_dev, made.st_ino)

    def _may_replace(self) -> bool:
        """Whether ``path`` is free, or holds a heartbeat (a pid line); else refuse it once, with a warning."""
        try:
            info = self.path.lstat()
        except FileNotFoundError:
            return True
        if stat.S_ISREG(info.st_mode) and info.st_size <= 11:
            with contextlib.suppress(OSError), self.path.open("rb") as file:  # a link swapped in: not opened
                if _HEARTBEAT_TEXT.fullmatch(file.read(16)) and self.path.lstat().st_ino == info.st_ino:
                    return True
        self.refused = "it exists and is not a heartbeat file (only a pid line is taken over)"
        print(f"{program_name()}: warning: not touching the heartbeat {shorten_path(self.path)}: "
              f"{self.refused}", file=sys.stderr)  # fmt: skip
        return False

    def _create(self) -> None:
        """The file with this process's pid, whole or not at all (a reader never sees it empty)."""
        self._forget()
        with replacing(self.path) as new:
            new.write_text(f"{os.getpid()}\n", encoding="ascii")
            self._made = os.open(new, os.O_RDONLY | getattr(os, "O_CLOEXEC", 0))

    def _forget(self) -> None:
        if self._made is not None:
            os.close(self._made)
            self._made = None

    def close(self) -> None:
        """The loop has ended: remove the file if it is still the one this process made, so the check says so."""
        if self._is_ours():
            with contextlib.suppress(OSError):
                self.path.unlink()
        self._forget()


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
