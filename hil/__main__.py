"""``python -m hil``: the same as the console script."""

from hil.cli import main

raise SystemExit(main())
