"""The stack as OS processes: ``stickslip up`` lifecycle, cross-process lock-step, and the
main job ``stickslip demo``. Wall-clock tests: few, bounded, tolerant.

Moves are judged on the board's ground truth (SPEC §6: within +-2.48 nm for 5 ms before
2 d / v_max + 50 ms of board time), read from the board's simulation-only observer port
(host.sim.truth), never on the firmware's own on-target flag."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import socket
import stat
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from host.client import Positioner
from host.sim.metrics import DEFAULT_WINDOW_M, segment_timeout_s
from host.sim.truth import TruthClient, judge_move
from host.stack.processes import Stack
from host.stack.state import truth_url

pytestmark = pytest.mark.wallclock


def _gone(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return True
    # a zombie of someone else's is still "there"; check its state
    try:
        return Path(f"/proc/{pid}/stat").read_text().split()[2] == "Z"
    except OSError:
        return True


@contextlib.contextmanager
def _up(state: Path, *args: str) -> Iterator[tuple[subprocess.Popen[str], dict[str, Any], dict[str, str]]]:
    """`stickslip up` with its own state file, running: (process, advertised state, env).
    Killed and its pipes closed on the way out, whatever happened. ``args``: instead of
    ``--host-port 0``."""
    env = dict(os.environ, STICKSLIP_STATE=str(state), PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "host.cli", "up", *(args or ("--host-port", "0"))], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert line.startswith("stickslip up: host socket://127.0.0.1:"), line
        yield proc, json.loads(state.read_text()), env
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for f in (proc.stdout, proc.stderr):
            if f is not None:
                f.close()


def test_up_advertises_the_stack_and_cleans_up_on_sigterm(tmp_path: Path) -> None:
    state = tmp_path / "up.json"
    with _up(state) as (proc, data, env):
        assert data["pid"] == proc.pid and len(data["pids"]) == 2 and data["tick_hz"] == "2000"
        # the state file names the ports that move the stage: only its owner reads it
        assert stat.S_IMODE(state.stat().st_mode) == 0o600
        # a second `up` on the same state file refuses (it once took over, then deleted it)
        second = subprocess.run([sys.executable, "-m", "host.cli", "up", "--host-port", "0"], env=env,
                                capture_output=True, text=True, timeout=30)
        assert second.returncode == 1 and f"already up (pid {proc.pid}" in second.stderr, second.stderr
        assert json.loads(state.read_text())["pid"] == proc.pid
        url = truth_url(data)  # the judge finds the board's observer port in the state file
        assert url is not None and url.startswith("socket://127.0.0.1:")
        assert len(data["token"]) == 12  # the token clients present (this file is 0600)
        with Positioner(data["host"], token=data["token"]) as axis, TruthClient(url) as truth:
            # closed loop first, as `stickslip demo` does: SPEC §6 times the settle from the
            # setpoint change, not from a mode switch's command and status round trips
            axis.set_mode("auto")
            result = judge_move(truth, lambda: axis.move_to("150nm"), 150e-9)
            assert result.reached, result
            assert abs(result.final_error_nm) <= DEFAULT_WINDOW_M * 1e9
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
        deadline = time.monotonic() + 5
        while not all(_gone(p) for p in data["pids"]) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert all(_gone(p) for p in data["pids"])
        assert not state.exists()


def test_cross_process_lockstep_stack_moves() -> None:
    """Lock-step across processes, judged on truth in board time (the firmware's virtual
    clock): the chapter's gains at 20 kHz settle a 100 nm step in a few ms."""
    with Stack(lockstep=True) as stack, stack.positioner() as axis, \
            stack.truth_client() as truth:
        assert stack.info()["tick_hz"] == "20000" and stack.info()["lockstep"] == "1"
        fine = judge_move(truth, lambda: axis.move_to("100nm"), 100e-9)
        assert fine.reached and fine.settle_time_ms is not None, fine
        assert fine.settle_time_ms < 50.0 and abs(fine.final_error_nm) <= DEFAULT_WINDOW_M * 1e9
        coarse = judge_move(truth, lambda: axis.move_to("200um"), 200e-6)
        assert coarse.reached and abs(coarse.final_error_nm) <= DEFAULT_WINDOW_M * 1e9, coarse
        assert axis.status().slip_events > 1000  # about 200 um / 180 nm sawtooth steps
    assert all(_gone(p) for p in stack.pids) if stack.pids else True


def test_a_lockstep_firmware_waits_for_a_board_that_gets_no_cpu() -> None:
    """In lock-step the board's time is the firmware's, so a board process that gets no CPU
    for a while (SIGSTOP for 0.4 s mid-move: a starved process on a loaded host) delays the
    firmware's next tick and nothing else: no exchange times out, no tick goes without its
    sample, nothing faults. Before, each of three 50 ms tries timed out and the firmware
    ticked on without the board (1 board timeout in this test)."""
    with Stack(lockstep=True) as stack, stack.positioner() as axis, \
            stack.truth_client() as truth:
        board_pid = stack.pids[0]

        def move_with_the_board_stopped() -> None:
            axis.move_to("20um")
            os.kill(board_pid, signal.SIGSTOP)
            try:
                time.sleep(0.4)
            finally:
                os.kill(board_pid, signal.SIGCONT)

        coarse = judge_move(truth, move_with_the_board_stopped, 20e-6)
        assert coarse.reached and abs(coarse.final_error_nm) <= DEFAULT_WINDOW_M * 1e9, coarse
        st = axis.status()
        assert st.faults == 0 and st.state == "on-target", st.as_dict()
    # the firmware's own count, from its statistics line at exit
    line = [ln for ln in stack.logs["firmware"].splitlines() if ln.startswith("firmware: ")][-1]
    assert line.endswith(", 0 board timeouts"), line


def test_demo_json_reaches_every_target_within_60_s() -> None:
    """Nominal stage: every target reached on truth (SPEC §6; the timeout extended by the
    firmware's silent time, virtual_board/observer.py), exit 0."""
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "host.cli", "demo", "--json"], capture_output=True, text=True,
                          timeout=120)
    wall = time.monotonic() - t0
    assert proc.returncode == 0, proc.stderr[-2000:] + proc.stdout[-2000:]
    report = json.loads(proc.stdout)
    assert report["all_reached"] is True
    assert report["judge"]["window_nm"] == pytest.approx(2.48) and report["judge"]["dwell_ms"] == 5.0
    targets = [r["target_nm"] for r in report["targets"]]
    assert targets == pytest.approx([100.0, 1e6, -5e5, 0.0])
    for r in report["targets"]:
        assert r["reached"] and abs(r["final_error_nm"]) <= 2.48, r
        # 2 d / v_max + 50 ms, plus the board time the firmware was silent (without a CPU)
        assert r["silent_ms"] >= 0.0
        assert r["settle_time_ms"] < segment_timeout_s(r["distance_nm"] * 1e-9) * 1e3 + r["silent_ms"]
        assert r["overshoot_nm"] >= 0.0
        assert r["firmware"] == "on-target", r  # its own verdict, asked after the judge's
    # the judge saw the stage densely enough for its verdicts: at least two truth samples per
    # 5 ms dwell over the judged time (one per 0.5 ms of board time is the board's rate while
    # it keeps up; behind its clock on a loaded machine it skips instants, never bursts: the
    # fixed "> 2000" once asked for a machine that keeps up: 1960 in a CI run where every target
    # was reached)
    judged_ms = sum(r["settle_time_ms"] + report["judge"]["dwell_ms"] for r in report["targets"])
    assert judged_ms > 1500.0  # the coarse moves alone take longer
    assert report["judge"]["truth_samples"] >= 2 * judged_ms / report["judge"]["dwell_ms"], report["judge"]
    assert report["targets"][0]["slip_events"] == 0  # the fine step never slips
    assert report["targets"][1]["slip_events"] > 5000  # 1 mm of ~180 nm steps
    assert report["stack"]["tick_hz"] == "2000"
    assert wall < 60.0


def test_demo_json_exits_1_when_truth_says_a_target_was_missed(tmp_path: Path) -> None:
    """A stage whose dead zone U0 is the amplifier's 150 V limit cannot step: the coarse
    targets are missed on truth (whatever the firmware says), the fine ones reached, exit 1.
    Bounded: each missed segment ends at its SPEC timeout (1.16 s, 1.72 s of board time)."""
    stage = tmp_path / "nostep.toml"
    stage.write_text("[board.physics]\nu0_v = 150.0\n")
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "host.cli", "demo", "--json", "--config", str(stage)],
                          capture_output=True, text=True, timeout=120)
    wall = time.monotonic() - t0
    assert proc.returncode == 1, proc.stderr[-2000:]
    report = json.loads(proc.stdout)
    assert report["all_reached"] is False
    reached = [r["reached"] for r in report["targets"]]
    assert reached == [True, False, False, True]  # 100 nm and back to ~0 in fine reach; 1 mm, -0.5 mm not
    missed = report["targets"][1]
    assert missed["settle_time_ms"] is None and abs(missed["final_error_nm"]) > 0.99e6  # it never left
    assert missed["slip_events"] < 1000  # a few periods tried, no 5000 steps
    assert wall < 60.0


def test_killing_up_with_sigkill_leaves_no_orphans(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """SIGKILL of `up` once left the board and firmware running, holding the port (issue
    10): they watch a pipe from it and stop when it closes; the stale state file is noticed."""
    from host.stack.state import running_stack

    state = tmp_path / "up.json"
    with _up(state) as (proc, data, env):
        host, _, port = data["host"][len("socket://"):].rpartition(":")
        proc.kill()
        proc.wait(10)
        deadline = time.monotonic() + 10
        while not all(_gone(p) for p in data["pids"]) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert all(_gone(p) for p in data["pids"]), data["pids"]
        with socket.socket() as s, pytest.raises(ConnectionRefusedError):
            s.settimeout(1.0)
            s.connect((host, int(port)))
        monkeypatch.setenv("STICKSLIP_STATE", str(state))
        assert running_stack() is None and not state.exists()  # stale, noticed, removed


def test_up_takes_the_config_s_host_port_and_a_tick_rate_with_a_unit(tmp_path: Path) -> None:
    """`[host] port` was ignored by `up`, and `tick_hz = "1kHz"` refused, though documented."""
    import socket

    with socket.socket() as s:  # a free port (the race with another process is harmless here)
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cfg = tmp_path / "stack.toml"
    cfg.write_text(f'[host]\nport = "socket://127.0.0.1:{port}"\n[firmware]\ntick_hz = "1kHz"\n')
    with _up(tmp_path / "up.json", "--config", str(cfg)) as (_, data, _env):
        assert data["host"] == f"socket://127.0.0.1:{port}" and data["tick_hz"] == "1000"


def test_a_cli_move_on_a_lockstep_stack_times_out_in_the_firmware_s_time(tmp_path: Path) -> None:
    """`up --lockstep` then `move 1mm` once timed out: the default timeout (2 x nominal + 2 s)
    counted wall time, and cross-process lock-step runs slower than real time."""
    with Stack(lockstep=True) as stack:
        env = stack.client_env() | {"STICKSLIP_STATE": str(tmp_path / "none.json")}
        # 0.5 s: nearly 3 x the 0.17 s this move takes in the firmware's time, and about half the
        # wall time cross-process lock-step needs for it (it runs at ~0.2 x real time, slower on
        # a loaded machine: the test holds there all the more)
        r = subprocess.run([sys.executable, "-m", "host.cli", "move", "0.3mm", "--json", "--timeout", "0.5s"],
                           env=env, capture_output=True, text=True, timeout=120)
        assert r.returncode == 0, r.stderr
        data = json.loads(r.stdout)
        assert data["result"] == "on-target" and abs(data["error_m"]) < 5e-9
        with stack.truth_client() as truth:  # and the stage is there on truth (SPEC §6)
            samples = truth.poll(2.0)
            assert samples and abs(samples[-1].position_m - 0.3e-3) <= DEFAULT_WINDOW_M
        # and a timeout still works: 50 ms of firmware time is not enough for 0.6 mm (0.34 s; the
        # client's firmware clock advances with the 10 Hz HEARTBEAT, so the move must outlast two)
        r = subprocess.run([sys.executable, "-m", "host.cli", "move", "-0.3mm", "--timeout", "50ms"], env=env,
                           capture_output=True, text=True, timeout=120)
        assert r.returncode == 1 and "not done within 0.05 s" in r.stderr, r.stderr
