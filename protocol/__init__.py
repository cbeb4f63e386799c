"""Wire contract of stickslip: message table, framing, CAN mapping, links, parameters and
stable codes. This package is the floor: it imports none of the other packages."""

# the compiled build of the hot path, when one exists for these sources (protocol.native):
# this package is imported before any other package's modules, so its finder is in place
# before a compiled module could be imported as Python
from protocol.native import activate as _activate_native

_activate_native()
