"""``python -m safe_shield``: the ``safe-shield`` command line."""

import sys

from .cli import main

sys.exit(main())
