"""``python -m emulator``: the same as the console script."""

from emulator.cli import main

raise SystemExit(main())
