"""``python -m emulator``: the same as the console script, whose command line lives above the package.

``etcs-emulator`` builds reports (:mod:`hil.outputs`), so its command line is
:mod:`hil.emulator_cmd`; this entry point is the one arrow from ``emulator`` to ``hil``,
and ruff's layering check exempts this file alone.
"""

from hil.emulator_cmd import main

raise SystemExit(main())
