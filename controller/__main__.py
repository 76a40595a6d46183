"""``python -m controller``: the same as the console script."""

from controller.cli import main

raise SystemExit(main())
