"""``python -m visuomotor.cli``: the ``visuomotor`` command."""

from visuomotor.cli import main

raise SystemExit(main())
