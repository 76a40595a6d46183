"""numba's ``njit`` as the project uses it: cached on disk where it can be, compiled anew where not.

numba reads its ``NUMBA_*`` environment variables once, when it is first imported, and takes
some of them on trust: ``NUMBA_NUM_THREADS=0`` ends that import in a traceback, ``100000``
ends the first parallel kernel in a segmentation fault (more threads than the machine starts),
an unknown ``NUMBA_THREADING_LAYER`` ends it in a traceback, and a value it cannot parse at
all is ignored with a warning a dozen lines long. Every compiled module imports numba through
this one, so the variables are checked here, before that import: a thread count that is not
an integer >= 1 or a threading layer numba does not know is one line and exit 2; a thread
count over the usable cores is lowered to them with a one-line warning (the kernels are
compute-bound: more threads only share the cores); any other value numba cannot parse is
a one-line warning (numba uses its default for it, as it says).
"""

from __future__ import annotations

import os
import re
import sys
import warnings
from collections.abc import Callable
from typing import Any, TypeVar, cast

from etcs_common.errors import ConfigError
from etcs_common.text import program_name, shorten

F = TypeVar("F", bound=Callable[..., Any])

#: The names numba's ``NUMBA_THREADING_LAYER`` takes (numba.np.ufunc.parallel's own list, and its default).
THREADING_LAYERS = ("default", "safe", "threadsafe", "forksafe", "tbb", "omp", "workqueue")
#: numba's warning about a variable it could not parse (numba.core.config._readenv), up to the traceback it appends.
_UNPARSED = re.compile(r"Environment variable '(?P<name>[^']*)' is defined but its associated value '(?P<value>.*?)' "
                       r"could not be parsed", re.DOTALL)  # fmt: skip


def usable_cores() -> int:
    """The cores this process may run on (its CPU affinity, as taskset or a container's cpuset sets it)."""
    try:
        return len(os.sched_getaffinity(0)) or 1
    except (AttributeError, OSError):  # not Linux
        return os.cpu_count() or 1


def _warn(text: str) -> None:
    print(f"{program_name()}: warning: {text}", file=sys.stderr)


def check_numba_environment(environ: Any = os.environ) -> None:
    """Refuse the ``NUMBA_*`` values numba would crash on, and lower a thread count over the usable cores.

    Changes ``environ`` (the process's environment: Dask's local workers inherit it) only to
    lower ``NUMBA_NUM_THREADS``. Raises one ConfigError naming every variable refused.
    """
    problems: list[str] = []
    threads_text = environ.get("NUMBA_NUM_THREADS")
    if threads_text is not None:
        try:
            threads: int | None = int(threads_text)  # numba's own parse: int() of the text
        except ValueError:
            threads = None
        if threads is None or threads < 1:
            problems.append(f"environment variable NUMBA_NUM_THREADS: expected an integer >= 1 (numba's thread count; "
                            f"unset it for one thread per core), but got '{shorten(threads_text)}'")  # fmt: skip
        elif threads > (cores := usable_cores()):
            environ["NUMBA_NUM_THREADS"] = str(cores)
            _warn(f"NUMBA_NUM_THREADS={threads} is more than the {cores} usable cores: {cores} threads instead")
    layer = environ.get("NUMBA_THREADING_LAYER")
    if layer is not None and layer.lower() not in THREADING_LAYERS:
        problems.append(f"environment variable NUMBA_THREADING_LAYER: expected one of {', '.join(THREADING_LAYERS)}, "
                        f"but got '{shorten(layer)}'")  # fmt: skip
    if problems:
        raise ConfigError(problems)


def _import_numba() -> Any:
    """``import numba``, its warnings about values it could not parse each made one line.

    Also imports ``numba.np.arraymath`` with scipy hidden, when scipy is not imported yet: that
    module asks once, at its import, whether scipy's BLAS is there, only to pick how ``np.dot``
    of two vectors is compiled (BLAS or a plain loop), and the asking imports ``scipy.linalg``:
    0.3-0.45 s of every compiled command's start here. No kernel of this project calls
    ``np.dot``; every other linear-algebra function asks again when it is compiled, and scipy
    imports as usual afterwards (tests/test_compiled.py).
    """
    hide_scipy = "scipy" not in sys.modules
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        if hide_scipy:
            sys.modules["scipy"] = None  # type: ignore[assignment]  # an import of it raises ImportError
        try:
            import numba
            import numba.np.arraymath  # numba imports it at the first compile or cache load anyway
        finally:
            if hide_scipy:
                del sys.modules["scipy"]
    for warning in caught:
        match = _UNPARSED.match(str(warning.message))
        if match:
            _warn(f"{shorten(match['name'])}='{shorten(match['value'])}' in the environment is not a value numba "
                  "can parse: ignored (numba's default)")  # fmt: skip
        else:  # anything else numba said while importing, as it said it (the filters in force decide)
            warnings.warn_explicit(warning.message, warning.category, warning.filename, warning.lineno)
    return numba


if "numba" not in sys.modules:  # once, before numba reads its environment
    check_numba_environment()
numba = _import_numba()


def compiled(function: F, *, nogil: bool = False) -> F:
    """``numba.njit(cache=True)``; without a writable cache directory, compiled anew in each process.

    ``nogil``: the kernel lets go of the interpreter lock while it runs (other threads' Python goes on).
    numba's cache does not key on it: a kernel given it must change its closure too (see hil.offline.simulate).
    """
    try:
        return cast(F, numba.njit(cache=True, nogil=nogil)(function))
    except RuntimeError:  # numba found no writable place for its cache (read-only install and home)
        return cast(F, numba.njit(nogil=nogil)(function))
