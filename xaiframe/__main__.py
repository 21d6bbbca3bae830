"""``python -m xaiframe`` is the ``xaiframe`` command."""
from xaiframe.cli.main import main

raise SystemExit(main())
