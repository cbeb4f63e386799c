"""``python -m host.cli``: the ``stickslip`` console script (the process stack starts its
board and firmware children this way)."""

import sys

from host.cli import main

sys.exit(main())
