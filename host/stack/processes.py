"""Start and stop the board and firmware as separate OS processes (``stickslip up``,
``stickslip demo``, the end-to-end tests).

Each child is ``python -m host.cli board|firmware ...``; it prints one ready line on
stdout (``BOARD_READY url=...`` / ``FIRMWARE_READY host=... tick_hz=...``) and serves until
SIGTERM. :class:`Stack` waits for both ready lines (bounded), and on :meth:`Stack.stop`
sends SIGTERM, waits, then SIGKILLs whatever is left and closes every pipe: nothing
outlives it. The board serves on a pty it creates (the firmware opens its slave path),
the firmware on a loopback TCP port for hosts. Both start at once: the firmware is given
the board's URL on its stdin (``firmware --board -``) when the board is ready, so their
start-ups (~0.5 s of imports each) overlap. The board also opens its simulation-only
observer port (``--truth``, an ephemeral loopback port): :attr:`Stack.truth_url` is where a
judge (:class:`host.sim.truth.TruthClient`) reads the board's ground truth, SPEC §6.
"""

from __future__ import annotations

import contextlib
import os
import selectors
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from typing import IO, TYPE_CHECKING, Any, Literal

from host.stack.state import TOKEN_ENV, format_token, new_token

if TYPE_CHECKING:
    from host.client import Positioner
    from host.sim.truth import TruthClient

__all__ = ["Stack", "StackError", "isolation_cpus"]


class StackError(RuntimeError):
    """A child process did not start (its stderr tail is in the message)."""


@dataclass
class _Child:
    name: str
    proc: subprocess.Popen[bytes]
    stderr: IO[bytes]
    ready: dict[str, str] = field(default_factory=dict)


def _parse_ready(line: str, tag: str) -> dict[str, str] | None:
    parts = line.strip().split()
    if not parts or parts[0] != tag:
        return None
    out = {}
    for p in parts[1:]:
        k, _, v = p.partition("=")
        out[k] = v
    return out


def isolation_cpus() -> tuple[int, list[int]]:
    """The CPUs of an isolated stack: the firmware's (the highest this process may run on)
    and the rest, for the board and the host. ValueError when this process may run on fewer
    than two."""
    cpus = sorted(os.sched_getaffinity(0))
    if len(cpus) < 2:
        raise ValueError(f"needs 2 CPUs, this process may run on {len(cpus)} ({cpus})")
    return cpus[-1], cpus[:-1]


class Stack:
    """Board + firmware processes connected by a pty; ``host_url`` is where hosts connect.

    ``lockstep``: the firmware's virtual clock drives the board (deterministic, free
    running); else both run on the wall clock. ``tick_hz``: firmware rate (default 2 kHz
    wall, 20 kHz lock-step). ``host_port``: TCP port on 127.0.0.1 (0: any free one).
    ``extra_board`` / ``extra_firmware``: more command-line arguments for the children.
    ``token``: the firmware's access token (48 bits; default: a fresh random one, given to
    the firmware in ``$STICKSLIP_TOKEN``; ``None`` for none). Hosts present it:
    :meth:`positioner`, :meth:`client_env`. ``isolate`` (wall clock only): the firmware on a
    CPU of its own (:func:`isolation_cpus`) with the longer spin of
    :func:`host.cli.stack.isolated_spin_ns`, the board on the others (:attr:`isolation`;
    the caller's own process is not moved: pin it, and its clients, to the others too).
    """

    def __init__(
        self,
        *,
        lockstep: bool = False,
        tick_hz: float | None = None,
        seed: int = 0,
        host_port: int = 0,
        config: str | None = None,
        extra_board: tuple[str, ...] = (),
        extra_firmware: tuple[str, ...] = (),
        token: int | None | Literal["new"] = "new",
        isolate: bool = False,
    ) -> None:
        if isolate and lockstep:
            raise ValueError("a lock-step stack runs on a virtual clock: nothing to isolate")
        self.isolation: tuple[int, list[int]] | None = isolation_cpus() if isolate else None
        """(the firmware's CPU, the board's CPUs) of an isolated stack, else None."""
        self.token: int | None = new_token() if token == "new" else (token if isinstance(token, int) else None)
        self.lockstep = lockstep
        self.tick_hz = tick_hz
        self.seed = seed
        self.host_port = host_port
        self.config = config
        self.extra_board = extra_board
        self.extra_firmware = extra_firmware
        self.board: _Child | None = None
        self.firmware: _Child | None = None
        self.host_url = ""
        self.board_url = ""
        self.truth_url = ""
        """The board's observer port (``socket://127.0.0.1:PORT``): BOARD_TRUTH for a judge."""
        self.truth_origins: dict[str, float] = {"powerup": 0.0}
        """The board's named truth frames: each origin in the power-up frame (m), from its
        power-up position and reference mark (virtual_board/index.py); give them to
        :class:`host.sim.truth.TruthClient` (``origins=``) to judge in the ``mark`` frame."""
        self.logs: dict[str, str] = {}
        """stderr of each child, captured when it stops (its last lines are its statistics)."""

    # ------------------------------------------------------------------ lifecycle
    def _spawn(self, name: str, args: list[str]) -> _Child:
        stderr = tempfile.TemporaryFile()  # noqa: SIM115 - owned by _Child, closed in stop()
        # the child's stdin is a pipe only we write to: when we die (even SIGKILL) the kernel
        # closes it, the child reads EOF and stops as on SIGTERM (firmware: ramp to 0 V)
        env = dict(os.environ, PYTHONUNBUFFERED="1", STICKSLIP_WATCH_STDIN="1")
        env.pop(TOKEN_ENV, None)
        if name == "firmware" and self.token is not None:
            env[TOKEN_ENV] = format_token(self.token)  # the environment: never argv, which `ps` shows
        proc = subprocess.Popen(
            [sys.executable, "-m", "host.cli", *args],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=stderr, env=env,
            start_new_session=True,  # Ctrl-C in a terminal reaches us, not the children directly
        )
        return _Child(name, proc, stderr)

    def _wait_ready(self, child: _Child, tag: str, timeout: float) -> dict[str, str]:
        assert child.proc.stdout is not None
        sel = selectors.DefaultSelector()
        sel.register(child.proc.stdout, selectors.EVENT_READ)
        deadline = time.monotonic() + timeout
        buf = b""
        try:
            while time.monotonic() < deadline:
                if not sel.select(timeout=max(0.0, deadline - time.monotonic())):
                    continue
                chunk = os.read(child.proc.stdout.fileno(), 4096)
                if not chunk:
                    break  # the child exited
                buf += chunk
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    ready = _parse_ready(line.decode(errors="replace"), tag)
                    if ready is not None:
                        child.ready = ready
                        return ready
        finally:
            sel.close()
        raise StackError(f"{child.name} did not start within {timeout:g} s: {self._tail(child)}")

    @staticmethod
    def _tail(child: _Child) -> str:
        with contextlib.suppress(OSError):
            child.stderr.seek(0)
            lines = child.stderr.read().decode(errors="replace").strip().splitlines()
            if lines:
                return lines[-1]
        code = child.proc.poll()
        return f"exit status {code}" if code is not None else "no output"

    def start(self, timeout: float = 30.0) -> Stack:
        """Start both processes and wait until they serve (raises :class:`StackError`)."""
        try:
            board_args = ["board", "--listen", "pty", "--seed", str(self.seed), "--truth", "socket://127.0.0.1:0",
                          *self.extra_board]
            fw_iso: list[str] = []
            if self.isolation is not None:
                from host.cli.stack import WALL_TICK_HZ, isolated_spin_ns

                fw_cpu, rest = self.isolation
                board_args += ["--cpu", ",".join(str(c) for c in rest)]
                spin_ns = isolated_spin_ns(self.tick_hz or WALL_TICK_HZ)
                fw_iso = ["--cpu", str(fw_cpu), "--spin-us", f"{spin_ns / 1e3:g}"]
            if self.lockstep:
                board_args.append("--lockstep")
            elif not any(a == "--sample-hz" for a in self.extra_board):
                # the board's sample clock at the firmware's tick (the rate its gains assume)
                from host.cli.stack import WALL_TICK_HZ

                board_args += ["--sample-hz", f"{self.tick_hz or WALL_TICK_HZ:g}"]
            if self.config:
                board_args += ["--config", self.config]
            self.board = self._spawn("board", board_args)
            # the firmware starts at once and reads the board's URL from its stdin (--board -):
            # the two processes' start-up (imports, ~0.5 s each) overlaps
            fw_args = ["firmware", "--board", "-", "--listen", f"socket://127.0.0.1:{self.host_port}",
                       *fw_iso, *self.extra_firmware]
            if self.lockstep:
                fw_args.append("--lockstep")
            if self.tick_hz is not None:
                fw_args += ["--tick-hz", f"{self.tick_hz:g}"]
            if self.config:
                fw_args += ["--config", self.config]
            self.firmware = self._spawn("firmware", fw_args)
            board_ready = self._wait_ready(self.board, "BOARD_READY", timeout)
            self.board_url = board_ready["url"]
            self.truth_url = board_ready.get("truth", "")
            if "powerup_m" in board_ready and "mark_m" in board_ready:
                from virtual_board.index import frame_origins

                self.truth_origins = frame_origins(float(board_ready["powerup_m"]), float(board_ready["mark_m"]))
            stdin = self.firmware.proc.stdin
            assert stdin is not None
            with contextlib.suppress(BrokenPipeError):  # it has exited: its ready wait says why
                stdin.write(self.board_url.encode() + b"\n")
                stdin.flush()
            self.host_url = self._wait_ready(self.firmware, "FIRMWARE_READY", timeout)["host"]
        except BaseException:
            self.stop()
            raise
        return self

    def alive(self) -> bool:
        return all(c is not None and c.proc.poll() is None for c in (self.board, self.firmware))

    @property
    def pids(self) -> list[int]:
        return [c.proc.pid for c in (self.board, self.firmware) if c is not None]

    def stop(self, timeout: float = 5.0) -> None:
        """SIGTERM both (firmware first: it ramps to 0 V), wait, SIGKILL leftovers (idempotent)."""
        for child in (self.firmware, self.board):
            if child is None:
                continue
            if child.proc.poll() is None:
                with contextlib.suppress(ProcessLookupError):
                    child.proc.send_signal(signal.SIGTERM)
                try:
                    child.proc.wait(timeout)
                except subprocess.TimeoutExpired:
                    with contextlib.suppress(ProcessLookupError):
                        child.proc.kill()
                    child.proc.wait(timeout)
            for pipe in (child.proc.stdin, child.proc.stdout):
                if pipe is not None:
                    with contextlib.suppress(OSError):
                        pipe.close()
            with contextlib.suppress(OSError):
                child.stderr.seek(0)
                self.logs[child.name] = child.stderr.read().decode(errors="replace")
            child.stderr.close()
        self.firmware = self.board = None

    def info(self) -> dict[str, Any]:
        """What ``up`` advertises in its state file (mode 0600: it holds the token)."""
        fw = self.firmware.ready if self.firmware else {}
        token = {"token": format_token(self.token)} if self.token is not None else {}
        return {"host": self.host_url, "board": self.board_url, "truth": self.truth_url, "pids": self.pids,
                **fw, **token}

    def positioner(self, **kwargs: Any) -> Positioner:
        """A client of this stack's firmware, with its token."""
        from host.client import Positioner

        return Positioner(self.host_url, token=self.token, **kwargs)

    def truth_client(self, **kwargs: Any) -> TruthClient:
        """A judge's observer on this stack's board (:class:`host.sim.truth.TruthClient`): on
        the wall clock it maps a command's instant onto board time (``wall_clock``), so that
        a settle counts from the setpoint change (SPEC §6); it knows the board's frames."""
        from host.sim.truth import TruthClient

        kwargs.setdefault("origins", self.truth_origins)
        return TruthClient(self.truth_url, wall_clock=not self.lockstep, **kwargs)

    def client_env(self) -> dict[str, str]:
        """``os.environ`` plus ``STICKSLIP_PORT`` and ``STICKSLIP_TOKEN`` of this stack (for CLI children)."""
        env = dict(os.environ, STICKSLIP_PORT=self.host_url)
        env.pop(TOKEN_ENV, None)
        if self.token is not None:
            env[TOKEN_ENV] = format_token(self.token)
        return env

    def __enter__(self) -> Stack:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
