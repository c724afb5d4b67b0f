"""``python -m airloop_bench`` == the ``airloop-bench`` console script."""

import sys

from .cli import main

sys.exit(main())
