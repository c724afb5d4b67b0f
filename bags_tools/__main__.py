"""``python -m bags_tools`` == ``airloop-bags``."""

import sys

from bags_tools.cli import main

sys.exit(main())
