"""10 MB of garbage into the board's observer port while the stage holds (issue 11's shared
machine; tests/test_fault_matrix.py's garbage case, repeated on one stack with CPU times).

For each repeat: a 150 nm (+ repeat) move, then 10 MB of random bytes with a DRIVE_DC frame
every 4 KB from a client that reads nothing. Prints how long the board took to read it,
the CPU the board and the firmware used meanwhile, and whether the firmware then reports a
fault half a second later (the board's watchdog latches after 0.3 s without a drive).

    python benchmarks/observer_flood.py --repeats 4
"""

from __future__ import annotations

import argparse
import os
import random
import socket
import time

from host.stack.processes import Stack
from protocol.framing import encode_frame


def _cpu_s(pid: int) -> float:
    with open(f"/proc/{pid}/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def _garbage() -> bytes:
    rng = random.Random(11)
    data = bytearray(rng.randbytes(10 * 1024 * 1024))
    for at in range(0, len(data) - 16, 4096):
        frame = encode_frame(at & 0xFF, 5, bytes(8))
        data[at:at + len(frame)] = frame
    return bytes(data)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=4)
    args = ap.parse_args()
    garbage = _garbage()
    faults = 0
    with Stack() as stack:
        assert stack.board is not None and stack.firmware is not None
        host, _, port = stack.truth_url[len("socket://"):].rpartition(":")
        for rep in range(args.repeats):
            with stack.positioner() as p:
                if p.status().fault:
                    p.clear()
                p.move_to((150 + rep) * 1e-9).wait(10)
                b0, f0, t0 = _cpu_s(stack.board.proc.pid), _cpu_s(stack.firmware.proc.pid), time.monotonic()
                with socket.create_connection((host, int(port)), timeout=2.0) as sock:
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
                    sock.sendall(garbage)
                wall = time.monotonic() - t0
                time.sleep(0.5)  # a latched board fault reaches the firmware's status within a heartbeat
                st = p.status()
                faults += bool(st.fault)
                print(f"repeat {rep}: 10 MB taken in {wall:.2f} s, board CPU {_cpu_s(stack.board.proc.pid) - b0:.2f} s, "
                      f"firmware CPU {_cpu_s(stack.firmware.proc.pid) - f0:.2f} s, fault {st.fault} ({st.flags!r})",
                      flush=True)
    print(f"{faults} of {args.repeats} repeats ended in a fault")


if __name__ == "__main__":
    main()
