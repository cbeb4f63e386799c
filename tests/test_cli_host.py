"""The host CLI's error paths and offline pieces (host/cli/motion.py, telemetry.py, params.py).

Every error a user can provoke -- bad unit, unreachable port, out-of-range target, a move
during a fault, no stack to talk to, a parameter out of range -- must exit non-zero with
exactly ONE line on stderr and no traceback. Those are checked on the real entry point
(``python -m host.cli`` as a subprocess); the ones that need a firmware use one small
stack (board + firmware processes over a pty) for the module. The CSV/plot helpers and
the progress display are checked in-process.
"""

from __future__ import annotations

import io
import json
import os
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from host.cli import main, motion, telemetry
from host.client import Positioner
from host.stack.processes import Stack
from host.units import format_length

REPO = Path(__file__).resolve().parent.parent
DEAD = "socket://127.0.0.1:1"  # nothing listens on port 1


#: the token of this module's stack, as a user's shell carries it after `export STICKSLIP_TOKEN=...`
_STACK_ENV: dict[str, str] = {}


def _env(tmp: Path, **extra: str) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if k not in ("STICKSLIP_PORT", "STICKSLIP_TOKEN")}
    env["STICKSLIP_STATE"] = str(tmp / "no-such-state.json")
    env.update(_STACK_ENV)
    env.update(extra)
    return env


def _run_many(tmp: Path, argvs: list[list[str]], timeout: float = 30.0) -> list[subprocess.CompletedProcess[str]]:
    """Run several CLI invocations side by side (each pays the interpreter start-up)."""
    procs = [subprocess.Popen([sys.executable, "-m", "host.cli", *argv], stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE, text=True, env=_env(tmp), cwd=REPO) for argv in argvs]
    out = []
    try:
        for argv, proc in zip(argvs, procs, strict=True):
            stdout, stderr = proc.communicate(timeout=timeout)
            out.append(subprocess.CompletedProcess(argv, proc.returncode, stdout, stderr))
    finally:
        for proc in procs:
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    return out


def _one_error_line(r: subprocess.CompletedProcess[str]) -> str:
    assert "Traceback" not in r.stderr, r.stderr
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith("stickslip: error: "), lines
    return lines[0]


# ---------------------------------------------------------------------- offline errors (subprocess)
def test_firmware_board_from_stdin_refuses_an_empty_or_missing_line(tmp_path: Path) -> None:
    """``firmware --board -`` (how Stack starts both processes at once) reads the board's URL
    from the first line of stdin; without one it says so in one line, exit 2."""
    for given, words in ((b"", ("stdin ended",)), (b"\n", ("empty",)), (b"x" * 5000, ("4096",))):
        r = subprocess.run([sys.executable, "-m", "host.cli", "firmware", "--board", "-"], input=given,
                           capture_output=True, env=_env(tmp_path), cwd=REPO, timeout=30)
        text = subprocess.CompletedProcess(r.args, r.returncode, r.stdout.decode(), r.stderr.decode())
        line = _one_error_line(text)
        assert r.returncode == 2 and "--board -" in line and all(w in line for w in words), (given[:10], line)


def test_a_reader_that_closed_stdout_ends_the_command_quietly() -> None:
    """`stickslip native status | head -1`: the reader is gone before the output is written.
    The command ends as SIGPIPE would end it (141), with no traceback (it printed 15 lines
    ending in BrokenPipeError and exited 1)."""
    r, w = os.pipe()
    os.close(r)  # the reader is gone before the child writes a byte
    try:
        proc = subprocess.run([sys.executable, "-m", "host.cli", "native", "status"], stdout=w,
                              stderr=subprocess.PIPE, text=True, timeout=60)
    finally:
        os.close(w)
    assert proc.returncode == 141 and proc.stderr == "", proc.stderr


def test_offline_errors_exit_nonzero_with_one_line(tmp_path: Path) -> None:
    cases: list[tuple[list[str], int, tuple[str, ...]]] = [
        # bad unit: refused before any connection
        (["move", "5parsec", "--port", DEAD], 2, ("TARGET", "parsec", "length")),
        (["move", "100nm", "--port", DEAD, "--timeout", "3 fortnights"], 2, ("--timeout",)),
        (["watch", "--rate", "10 furlongs", "--port", DEAD], 2, ("--rate",)),
        # unreachable port
        (["status", "--port", DEAD], 3, (DEAD, "stickslip up", "--port")),
        (["move", "100nm", "--port", DEAD], 3, (DEAD,)),
        (["status", "--port", "bogus://x"], 2, ("--port", "bogus")),
        # out-of-range target (beyond any travel: refused locally)
        (["move", "1m", "--port", DEAD], 2, ("TARGET", "200 mm")),
        # no --port and no state file
        (["status"], 3, ("stickslip up", "--port")),
        (["move", "1um"], 3, ("stickslip up", "--port")),
        # parameters: out of range, unknown, read-only, unreadable
        (["param", "set", "ontarget.window", "2mm", "--port", DEAD], 2, ("ontarget.window", "outside")),
        (["param", "set", "fine.kp", "-1", "--port", DEAD], 2, ("fine.kp", "outside")),
        (["param", "set", "watchdog.host_timeout", "5V", "--port", DEAD], 2, ("watchdog.host_timeout", "time")),
        (["param", "set", "fine.kq", "1", "--port", DEAD], 2, ("fine.kq", "fine.kp")),
        (["param", "get", "nope", "--port", DEAD], 2, ("nope",)),
        (["param", "set", "info.tick_hz", "1kHz", "--port", DEAD], 2, ("info.tick_hz", "read-only")),
        (["param", "set", "coarse.law", "zigzag", "--port", DEAD], 2, ("coarse.law", "uf", "bc")),
    ]
    t0 = time.monotonic()
    results = _run_many(tmp_path, [argv for argv, _, _ in cases])
    elapsed = time.monotonic() - t0
    for (argv, code, words), r in zip(cases, results, strict=True):
        line = _one_error_line(r)
        assert r.returncode == code, (argv, r.returncode, line)
        for word in words:
            assert word in line, (argv, line)
        assert r.stdout == "", (argv, r.stdout)
    assert elapsed < 25.0  # an unreachable port fails fast, it does not hang


# ---------------------------------------------------------------------- in-process
def test_default_port_comes_from_the_state_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    state = tmp_path / "up.json"
    state.write_text(json.dumps({"host": DEAD, "pid": os.getpid()}))
    monkeypatch.delenv("STICKSLIP_PORT", raising=False)
    monkeypatch.setenv("STICKSLIP_STATE", str(state))
    assert main(["status"]) == 3
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and DEAD in err[0]
    monkeypatch.setenv("STICKSLIP_PORT", "socket://127.0.0.1:2")  # the environment wins over the file
    assert main(["stop"]) == 3
    assert "127.0.0.1:2" in capsys.readouterr().err


def test_unwrap_time_us_across_the_u32_wrap() -> None:
    top = 2**32
    assert telemetry.unwrap_time_us([top - 1000, top - 500, 0, 500, 1500]) == [0, 500, 1000, 1500, 2500]
    assert telemetry.unwrap_time_us([]) == []
    assert telemetry.unwrap_time_us([7]) == [0]


def _write_record(path: Path, n: int = 200) -> None:
    lines = ["# stickslip record: test", "# url: socket://127.0.0.1:9", "# rate_hz: 1000",
             ",".join(telemetry._RECORD_COLUMNS)]
    for i in range(n):
        target = 100e-9 if i >= 20 else 0.0
        x = target * (1 - 0.9 ** max(0, i - 20))
        lines.append(f"{i * 1e-3:.6f},{x:.12g},{target:.12g},{x / 1e-9:.6g},auto")
    path.write_text("\n".join(lines) + "\n")


def test_read_record_and_plot(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("matplotlib")
    csv_path = tmp_path / "step.csv"
    _write_record(csv_path)
    meta, cols = telemetry.read_record(csv_path)
    assert meta["rate_hz"] == "1000" and meta["url"] == "socket://127.0.0.1:9"
    assert len(cols["time_s"]) == 200 and cols["target_m"][-1] == pytest.approx(100e-9)
    png = tmp_path / "out.png"
    assert main(["plot", str(csv_path), "-o", str(png)]) == 0
    assert png.stat().st_size > 10_000 and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert "200 samples" in capsys.readouterr().out
    assert main(["plot", str(csv_path)]) == 0  # default output: beside the CSV
    assert (tmp_path / "step.png").exists()


def test_plot_errors_are_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "bad.csv"
    bad.write_text("a,b\n1,2\n")
    assert main(["plot", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "missing column" in err[0]
    assert main(["plot", str(tmp_path / "missing.csv")]) == 2
    assert len(capsys.readouterr().err.strip().splitlines()) == 1
    garbled = tmp_path / "garbled.csv"
    garbled.write_text("time_s,position_m,target_m,voltage_v,mode\n0,1,2,x,auto\n")
    assert main(["plot", str(garbled)]) == 2
    assert "row 2" in capsys.readouterr().err


def test_record_refuses_a_missing_directory_before_connecting(tmp_path: Path,
                                                              capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["record", "--seconds", "1", str(tmp_path / "nope" / "x.csv"), "--port", DEAD]) == 2
    assert "does not exist" in capsys.readouterr().err
    assert main(["record", "--seconds", "0s", str(tmp_path / "x.csv"), "--port", DEAD]) == 2
    assert "--seconds" in capsys.readouterr().err


class _Tty(io.StringIO):
    def isatty(self) -> bool:
        return True


def _status(position_m: float, moving: bool = True) -> motion.Status:
    from protocol.enums import ErrorCode, Mode, StatusFlag

    return motion.Status(position_m=position_m, target_m=1e-3, mode=Mode.AUTO,
                         flags=StatusFlag.MOVING if moving else StatusFlag.ON_TARGET,
                         last_error=ErrorCode.OK, voltage_v=0.0, frequency_hz=0.0, slip_events=0, faults=0,
                         tick_overruns=0, moves_done=0)


def test_progress_in_place_on_a_terminal_plain_lines_otherwise(monkeypatch: pytest.MonkeyPatch) -> None:
    clock = [100.0]
    monkeypatch.setattr(motion.time, "monotonic", lambda: clock[0])
    for stream, live in ((_Tty(), True), (io.StringIO(), False)):
        prog = motion._Progress(stream, 1e-3)
        prog.start(_status(0.0))
        for i in range(200):  # 2 s of 10 ms polls
            clock[0] += 0.01
            prog.update(_status(i * 5e-6))
        prog.finish()
        text = stream.getvalue()
        if live:
            assert text.count("\r") >= 20 and text.count("\n") == 1  # one line rewritten in place
        else:
            assert "\r" not in text and 3 <= text.count("\n") <= 7  # a few plain lines
            assert text.startswith("moving to 1.000000 mm from 0.0 nm")
        assert "error" in text and "auto" in text and "moving" in text


def test_lengths_keep_nm_resolution() -> None:
    assert format_length(1e-3 + 0.4e-9) == "1.000000 mm"
    assert format_length(523.4121e-6) == "523.412 um"
    assert format_length(-12.34e-9, signed=True) == "-12.3 nm"
    assert format_length(0.5e-9, signed=True) == "+0.5 nm"


# ---------------------------------------------------------------------- against a stack (subprocess)
@pytest.fixture(scope="module")
def stack_url() -> Iterator[str]:
    stack = Stack()
    stack.start()
    _STACK_ENV["STICKSLIP_TOKEN"] = stack.client_env()["STICKSLIP_TOKEN"]
    try:
        yield stack.host_url
    finally:
        _STACK_ENV.clear()
        stack.stop()
    assert not stack.alive()


@pytest.mark.wallclock
def test_firmware_refusals_and_timeouts_are_one_line(stack_url: str, tmp_path: Path) -> None:
    # soft limit: the firmware refuses (SOFT_LIMIT): exit 4 as every refusal, the limits named
    (r,) = _run_many(tmp_path, [["move", "150mm", "--port", stack_url]])
    line = _one_error_line(r)
    assert r.returncode == 4 and "SOFT_LIMIT" in line and "100 mm" in line

    # a move that cannot finish in time: exit 1, and the axis was stopped
    (r,) = _run_many(tmp_path, [["move", "3mm", "--port", stack_url, "--timeout", "300ms", "--json"]])
    line = _one_error_line(r)
    assert r.returncode == 1 and "not done within 0.3 s" in line and "stopped the axis" in line
    data = json.loads(r.stdout)
    assert data["result"] == "timeout" and "moving" not in data["flags"]
    with Positioner(stack_url, token=_STACK_ENV["STICKSLIP_TOKEN"]) as p:
        time.sleep(0.05)
        st = p.status()
        assert not st.moving and 0.0 < st.position_m < 2.5e-3, st.as_dict()


@pytest.mark.wallclock
def test_a_move_during_a_fault_is_refused(stack_url: str, tmp_path: Path) -> None:
    with Positioner(stack_url, token=_STACK_ENV["STICKSLIP_TOKEN"]) as p:
        p.estop()
        assert p.status().state == "estop"
    # one after the other: the firmware serves one host at a time (the newest wins)
    for argv in (["move", "200nm", "--port", stack_url], ["move", "1um", "--rel", "--port", stack_url, "--json"]):
        (r,) = _run_many(tmp_path, [argv])
        line = _one_error_line(r)
        assert r.returncode == 4 and "FAULT_ACTIVE" in line and "stickslip clear" in line  # as SOFT_LIMIT
        assert r.stdout == ""
    (r,) = _run_many(tmp_path, [["clear", "--port", stack_url, "--json"]])
    assert r.returncode == 0 and json.loads(r.stdout)["state"] == "idle"


def test_version_and_python_m_host(tmp_path: Path) -> None:
    """`stickslip --version` once failed; `python -m host` is the script where it is not on PATH."""
    from importlib.metadata import version

    for module in ("host", "host.cli"):
        r = subprocess.run([sys.executable, "-m", module, "--version"], capture_output=True, text=True,
                           env=_env(tmp_path), cwd=REPO, timeout=30)
        assert r.returncode == 0 and r.stdout.strip() == f"stickslip {version('stickslip')}", (r.stdout, r.stderr)


def test_demo_refuses_a_bad_config_and_a_plot_without_matplotlib_before_starting(tmp_path: Path) -> None:
    """A bad --config once waited 30 s for a board and exited 3; --plot without matplotlib ran
    the whole demo and then ended in a traceback."""
    import time

    t0 = time.monotonic()
    (r,) = _run_many(tmp_path, [["demo", "--config", str(tmp_path / "missing.toml")]])
    assert r.returncode == 2 and "missing.toml" in _one_error_line(r)
    code = ("import sys; sys.modules['matplotlib'] = None\n"
            "from host.cli import main\n"
            f"sys.exit(main(['demo', '--plot', {str(tmp_path / 'x.png')!r}]))\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=_env(tmp_path), cwd=REPO,
                       timeout=60)
    assert r.returncode == 2 and "matplotlib" in _one_error_line(r)
    assert time.monotonic() - t0 < 20.0  # refused up front: no stack was started


def test_up_can_on_a_virtual_channel_suggests_no_command_that_cannot_reach_it() -> None:
    from host.stack.can_stack import run_up_can

    lines: list[str] = []
    assert run_up_can(f"virtual:hint-{os.getpid()}", axes=1, lockstep=True, stop=lambda: True,
                      out=lines.append) == 0
    text = "\n".join(lines)
    assert "reachable only from this process" in text and "stickslip status --port" not in text
