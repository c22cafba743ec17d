"""``python -m benchctl``: the same as the ``benchctl`` command."""

from benchctl.cli import main

raise SystemExit(main())
