"""``python -m host``: the ``stickslip`` console script, for environments without the script
on PATH (the same as ``python -m host.cli``)."""

import sys

from host.cli import main

sys.exit(main())
