"""``python -m edgebc.runtime.profiler`` is ``edge-profile``."""

import sys

from .cli import main

sys.exit(main())
