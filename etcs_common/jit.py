"""numba's ``njit`` as the project uses it: cached on disk where it can be, compiled anew where not."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, TypeVar, cast

import numba

F = TypeVar("F", bound=Callable[..., Any])


def compiled(function: F) -> F:
    """``numba.njit(cache=True)``; without a writable cache directory, compiled anew in each process."""
    try:
        return cast(F, numba.njit(cache=True)(function))
    except RuntimeError:  # numba found no writable place for its cache (read-only install and home)
        return cast(F, numba.njit(function))
