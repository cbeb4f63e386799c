"""Wire contract of stickslip: message table, framing, CAN mapping, links, parameters and
stable codes. This package is the floor: it imports none of the other packages."""
