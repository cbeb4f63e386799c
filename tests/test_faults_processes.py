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

from host.client import CommandRefused, Positioner
from host.stack.processes import Stack
from protocol.enums import ErrorCode, Mode, StatusFlag

REPO = Path(__file__).resolve().parent.parent


def test_board_killed_the_firmware_faults_board_lost_and_keeps_serving(tmp_path: Path) -> None:
    stack = Stack()
    stack.start()
    try:
        assert stack.board is not None and stack.firmware is not None
        with Positioner(stack.host_url) as p:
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
        env = {k: v for k, v in os.environ.items() if k != "STICKSLIP_PORT"}
        env["STICKSLIP_STATE"] = str(tmp_path / "no-such-state.json")
        run = subprocess.run([sys.executable, "-m", "host.cli", "move", "300nm", "--port", stack.host_url],
                             capture_output=True, text=True, timeout=30, env=env, cwd=REPO)
        assert run.returncode == 1 and "BOARD_LOST" in run.stderr, run.stderr
        assert stack.firmware.proc.poll() is None
    finally:
        stack.stop()
