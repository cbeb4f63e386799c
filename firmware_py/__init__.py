"""The stickslip controller firmware: a cooperative fixed-tick executive running the
fine (PI + rate limiter) and coarse (U/f stepping) loops, a supervisor and safety logic.
It knows no plant: it sees the driver board only through :class:`firmware_py.board_port.BoardPort`."""

import protocol  # noqa: F401  (first: it loads the compiled build of the hot path if there is one)
