"""``python -m torchbtf``: the command line (see :mod:`torchbtf.cli`)."""
from .cli import main

raise SystemExit(main())
