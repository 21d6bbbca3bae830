"""``python -m xaiframe`` is the ``xaiframe`` command."""
from .cli import main

raise SystemExit(main())
