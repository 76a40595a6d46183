"""One exception tree for the project, caught once at each command-line boundary; the exit codes; a run's early end."""

from __future__ import annotations

from dataclasses import dataclass

#: Exit codes of every command: a run that completed but failed its checks, and bad input or
#: setup (a file, a flag, a bus that cannot be used). Signals give 128 + the signal number.
EXIT_FAILED = 1
EXIT_BAD_INPUT = 2


@dataclass(frozen=True)
class Abort:
    """Why a run stopped before the end of its scenario, and the exit code that calls for."""

    reason: str
    exit_code: int

    @classmethod
    def plant_diverged(cls, t0_s: float, period_s: float, theta_rad: float, omega_rad_s: float) -> Abort:
        """The plant state left the finite numbers in the period starting at ``t0_s``: the run failed."""
        return cls(
            f"the plant state became non-finite between t = {t0_s:.6g} s and {t0_s + period_s:.6g} s "
            f"(angle {theta_rad!r} rad, rate {omega_rad_s!r} rad/s): check the plant parameters",
            EXIT_FAILED,
        )


class EtcsError(Exception):
    """Base of every error this project raises on purpose."""


class ConfigError(EtcsError, ValueError):
    """A scenario or parameter file is unreadable or breaks a rule.

    ``problems`` holds every rule broken, each already naming the file and the key,
    so the user fixes everything in one go.
    """

    def __init__(self, problems: list[str]) -> None:
        self.problems = list(problems)
        super().__init__("; ".join(self.problems))


class ContractError(EtcsError):
    """The bus contract (the DBC) is missing a message or signal the code relies on."""


class FrameError(EtcsError, ValueError):
    """A frame could not be encoded (for instance a non-finite value was asked for)."""


class BusSetupError(EtcsError, OSError):
    """The CAN bus could not be opened."""


class BusConflictError(EtcsError):
    """Another node in this node's role is on the bus (two rigs, or two ECUs, on one channel)."""


class OutputError(EtcsError, OSError):
    """An output folder or file cannot be written (found before the run, not after it)."""


class Interrupted(BaseException):
    """SIGINT or SIGTERM before a run started: unwinds like KeyboardInterrupt (no ``except Exception`` stops it)."""

    def __init__(self, signum: int) -> None:
        self.signum = signum
        super().__init__(signum)
