"""Host side of stickslip: the ``stickslip`` CLI, the Python client and the in-process
composition of firmware and virtual board (the only package that imports the others)."""
