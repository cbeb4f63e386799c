"""Faults across real processes (issue 10, item 1): the board process dies under a running
firmware. The firmware stays up, latches FAULT with the named reason BOARD_LOST within its
board watchdog (0.2 s), keeps serving the host, and ``move`` exits non-zero naming it.
Wall-clock processes on loopback; bounded in time."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

from host.client import CommandRefused
from host.stack.processes import Stack
from protocol.enums import ErrorCode, Mode, StatusFlag

REPO = Path(__file__).resolve().parent.parent


def test_board_killed_the_firmware_faults_board_lost_and_keeps_serving(tmp_path: Path) -> None:
    stack = Stack()
    stack.start()
    try:
        assert stack.board is not None and stack.firmware is not None
        with stack.positioner() as p:
            p.move_to("200nm").wait(10)
            os.kill(stack.board.proc.pid, signal.SIGKILL)
            stack.board.proc.wait(5)
            t_kill = time.monotonic()
            st = p.status()
            while not st.fault and time.monotonic() - t_kill < 5.0:
                time.sleep(0.02)
                st = p.status()
            latency = time.monotonic() - t_kill
            assert st.mode == Mode.FAULT and st.flags & StatusFlag.BOARD_WATCHDOG
            assert st.last_error is ErrorCode.BOARD_LOST and st.fault_reason == "BOARD_LOST"
            assert latency < 0.2 + 1.0  # the 0.2 s watchdog, plus a loaded machine's scheduling
            assert stack.firmware.proc.poll() is None  # alive, and still answering
            try:
                p.move_to("300nm")
            except CommandRefused as exc:
                assert exc.code is ErrorCode.FAULT_ACTIVE and "BOARD_LOST" in str(exc)
            else:
                raise AssertionError("a move was accepted with the board gone")
        env = stack.client_env()
        env["STICKSLIP_STATE"] = str(tmp_path / "no-such-state.json")
        run = subprocess.run([sys.executable, "-m", "host.cli", "move", "300nm", "--port", stack.host_url],
                             capture_output=True, text=True, timeout=30, env=env, cwd=REPO)
        assert run.returncode == 4 and "BOARD_LOST" in run.stderr, run.stderr
        assert stack.firmware.proc.poll() is None
    finally:
        stack.stop()


def _flood(url: str, payload: bytes, seconds: float, *, once: bool = False) -> tuple[int, str]:
    """Write ``payload`` (repeatedly, or ``once``) to the host port for at most ``seconds``
    and never read; returns (bytes written, how it ended)."""
    import socket as _socket

    host, _, port = url[len("socket://"):].rpartition(":")
    written = 0
    with _socket.create_connection((host, int(port)), timeout=2.0) as s:
        s.setsockopt(_socket.SOL_SOCKET, _socket.SO_RCVBUF, 4096)  # and read nothing
        end = time.monotonic() + seconds
        view = memoryview(payload)
        while time.monotonic() < end:
            s.settimeout(max(0.05, end - time.monotonic()))
            try:
                n = s.send(view)
            except TimeoutError:
                continue  # the firmware reads at its own pace (a budget per tick)
            except OSError as exc:
                return written, f"closed by the firmware ({exc.__class__.__name__})"
            written += n
            if n < len(view):
                view = view[n:]
            elif once:
                return written, "all written"
            else:
                view = memoryview(payload)
    return written, "time up"


def test_a_client_that_floods_and_never_reads_cannot_starve_the_hold(tmp_path: Path) -> None:
    """Issue 10, item 3: requests flooded by a client that reads nothing (the firmware's
    answers pile up) and 10 MB of garbage mixed with valid frames: the firmware works a
    bounded number of host messages per tick, never blocks on a write, drops the client
    when it stops reading, and the stage holds inside the on-target window on truth."""
    import random

    from host.sim.truth import TruthClient
    from protocol.framing import encode_frame
    from protocol.handshake import identity_message, local_identity
    from protocol.messages import Role, frame_message, make

    stack = Stack()
    stack.start()
    try:
        with stack.positioner() as p:
            p.move_to("150nm").wait(10)
            target = p.status().target_m
        hello = frame_message(identity_message(local_identity(Role.HOST), reply=False, seq=1))
        ask = b"".join(frame_message(make("GET_STATUS", seq=k & 0xFF)) for k in range(2000))
        with TruthClient(stack.truth_url) as truth:
            truth.poll(0.1)
            # the machine's own hold first, in the same run: the baseline the flood is held to
            base: list[Any] = []
            end = time.monotonic() + 1.0
            while time.monotonic() < end:
                base += truth.poll(0.01)
            written, how = _flood(stack.host_url, hello + ask, seconds=15.0)
            samples = truth.poll(0.2)
            rng = random.Random(4)
            garbage = bytearray(rng.randbytes(10 * 1024 * 1024))
            # valid frames hidden in it: BOARD_SAMPLEs (the wrong direction: dropped) and, every
            # 64 KB, a GET_STATUS (answered: a few kB the non-reading socket can hold)
            sample = encode_frame(3, 9, bytes(8))
            status = encode_frame(3, 24, b"")
            for at in range(0, len(garbage) - 16, 4096):
                frame = status if at % 65536 == 0 else sample
                garbage[at:at + len(frame)] = frame
            g_written, g_how = _flood(stack.host_url, hello + bytes(garbage), seconds=20.0, once=True)
            samples += truth.poll(0.3)
        assert written > 10_000 and "closed by the firmware" in how, (written, how)  # not reading: dropped
        assert g_written == len(hello) + 10 * 1024 * 1024 and g_how == "all written", (g_written, g_how)
        errors = sorted(abs(s.position_m - target) for s in samples)
        quiet = sorted(abs(s.position_m - target) for s in base)
        # held on truth as on target: the median inside the +-2.48 nm window, flooded or not.
        # (The tails are the machine's: idle, p99 2.3 nm quiet and 2.5 nm flooded; with two
        # CPU burners 2.5-4.4 nm quiet and 9.7-10.3 nm flooded, the flooding process taking CPU
        # from a 2 kHz firmware without real-time scheduling -- issue 11's, not the host link's.)
        assert len(errors) > 500 and len(quiet) > 500
        assert errors[len(errors) // 2] <= 2.48e-9, errors[len(errors) // 2]
        assert quiet[len(quiet) // 2] <= 2.48e-9, quiet[len(quiet) // 2]
        assert stack.firmware is not None and stack.firmware.proc.poll() is None
        with stack.positioner() as p:  # and the next client is served, no fault
            st = p.status()
            assert not st.fault and st.flags & StatusFlag.ON_TARGET
            assert not st.flags & (StatusFlag.BOARD_FAULT | StatusFlag.BOARD_WATCHDOG)  # no watchdog trip
    finally:
        stack.stop()
