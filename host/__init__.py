"""Host side of stickslip: the ``stickslip`` CLI, the Python client and the in-process
composition of firmware and virtual board (the only package that imports the others)."""

import protocol  # noqa: F401  (first: it loads the compiled build of the hot path if there is one)
