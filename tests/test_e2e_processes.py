"""End-to-end across real processes: ``stickslip board`` and ``stickslip firmware`` as OS
processes connected by a pty (host.stack.processes.Stack, wall clock, default 2 kHz tick), the Python
client and the ``stickslip`` CLI as subprocesses over the firmware's loopback TCP port.

One module-scoped stack serves every test (start-up costs about 1.5 s); the last test
stops it and checks that nothing outlives it: processes, our file descriptors (pipes,
sockets, ptys), child processes of this test process, the host listening port.

Moves are judged as SPEC §6 says, on the board's ground truth, not on the firmware's own
on-target flag nor the interferometer: a judge (host.sim.truth) reads BOARD_TRUTH from the
board's simulation-only observer port and feeds host.sim.metrics.SegmentTracker. Reached =
within +-2.48 nm (+-2 counts) for 5 ms before 2 d / v_max + 50 ms of board time, plus the
board time the board heard nothing from a firmware without a CPU (BOARD_SILENCE; a shared or
virtual machine takes whole milliseconds back; the lock-step judge adds its injected stalls
the same way).

Wall-clock bounds are loose on purpose (a noisy 2-core machine); what must hold is
asserted tightly: reached on truth in SPEC §6's window, the state words, refusal codes.
"""

from __future__ import annotations

import contextlib
import csv
import json
import os
import selectors
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import pytest

from host.client import CommandRefused, MoveTimeout, Positioner, Status
from host.sim.metrics import DEFAULT_WINDOW_M, V_MAX_M_PER_S, TargetResult, segment_timeout_s
from host.sim.truth import TruthClient, TruthSample, judge_move
from host.stack.processes import Stack
from protocol.enums import ErrorCode, Mode

pytestmark = pytest.mark.wallclock

REPO = Path(__file__).resolve().parent.parent
TOL_M = 5e-9


def _own_fds() -> set[int]:
    out = set()
    for name in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{name}")
        except OSError:
            continue
        if "/mpl-data/fonts/" not in target:
            out.add(int(name))
    return out


def _fd_targets(fds: set[int]) -> list[str]:
    out = []
    for fd in sorted(fds):
        with contextlib.suppress(OSError):
            out.append(f"{fd} -> {os.readlink(f'/proc/self/fd/{fd}')}")
    return out


def _children(of: int) -> set[int]:
    """Pids whose parent is ``of`` (zombies included: an unreaped child is a leak too)."""
    kids = set()
    for name in os.listdir("/proc"):
        if not name.isdigit():
            continue
        try:
            stat = Path(f"/proc/{name}/stat").read_text()
        except OSError:
            continue
        ppid = int(stat.rpartition(")")[2].split()[1])
        if ppid == of:
            kids.add(int(name))
    return kids


def _pid_alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    return True


class _Fixture:
    def __init__(self, tmp: Path) -> None:
        self.fds_before = _own_fds()
        self.children_before = _children(os.getpid())
        self.stack = Stack()
        self.tmp = tmp
        self.t_start = time.monotonic()
        self.stack.start()
        self.start_s = time.monotonic() - self.t_start
        self.url = self.stack.host_url
        self.truth_url = self.stack.truth_url
        self.pids = list(self.stack.pids)

    def env(self) -> dict[str, str]:
        """The CLI's environment: never a user's running `stickslip up`."""
        env = {k: v for k, v in os.environ.items() if k not in ("STICKSLIP_PORT", "STICKSLIP_TOKEN")}
        env["STICKSLIP_STATE"] = str(self.tmp / "no-such-state.json")
        env["STICKSLIP_TOKEN"] = self.stack.client_env()["STICKSLIP_TOKEN"]
        return env

    def cli(self, *argv: str, timeout: float = 30.0) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "host.cli", *argv], capture_output=True, text=True,
                              timeout=timeout, env=self.env(), cwd=REPO)


@pytest.fixture(scope="module")
def e2e(tmp_path_factory: pytest.TempPathFactory) -> Iterator[_Fixture]:
    fx = _Fixture(tmp_path_factory.mktemp("e2e"))
    try:
        yield fx
    finally:
        fx.stack.stop()


def _judged(truth: TruthClient, p: Positioner, target_m: float) -> tuple[TargetResult, float]:
    """Move to ``target_m`` and judge it on the ground truth (SPEC §6 window, dwell, timeout
    plus the silent time), from the setpoint change: an IDLE firmware is switched to AUTO
    before the segment starts. Returns the result and the segment's silent time (s)."""
    if p.status().mode == Mode.IDLE:
        p.set_mode("auto")
    truth.poll()
    silent0 = truth.silent_s
    result = judge_move(truth, lambda: p.move_to(target_m), target_m)
    silent = truth.silent_s - silent0
    if not result.reached:
        st = p.status()
        pytest.fail(f"not reached on truth: {result}, {silent * 1e3:.1f} ms silent; firmware: {st.state}, "
                    f"flags {st.flag_names}", pytrace=False)
    return result, silent


def _truth_hold(truth: TruthClient, target_m: float, seconds: float = 0.1) -> tuple[float, list[float]]:
    """Median |true position - target| over at least ``seconds`` of the truth stream (m), and
    all of them. The board streams a sample every 0.5 ms of *board* time; a board process
    starved on a loaded machine streams fewer per wall second, so this collects until it
    has half of them, waiting up to 20 x ``seconds`` + 2 s of wall time."""
    samples: list[TruthSample] = []
    need = 0.5 * seconds / 0.5e-3
    end = time.monotonic() + seconds
    give_up = time.monotonic() + 20 * seconds + 2.0
    while time.monotonic() < end or (len(samples) < need and time.monotonic() < give_up):
        samples += truth.poll(0.01)
    errors = sorted(abs(s.position_m - target_m) for s in samples)
    assert len(errors) >= need, len(errors)
    return errors[len(errors) // 2], errors


def _read_on_target(p: Positioner, within_s: float = 1.0) -> Status:
    """The first status read that says on-target. In between the axis must stay in AUTO,
    never faulted: holding, or briefly saturated when a hold at the edge of the fine reach
    makes the supervisor re-centre the contact with one coarse step (wall clock, 2 kHz)."""
    deadline = time.monotonic() + within_s
    seen = []
    while True:
        st = p.status()
        seen.append(st.state)
        assert st.mode is Mode.AUTO and st.state in ("on-target", "holding", "saturated"), st.as_dict()
        if st.state == "on-target" or time.monotonic() > deadline:
            assert st.state == "on-target", seen
            return st
        time.sleep(0.01)


def test_stack_starts_as_two_processes(e2e: _Fixture) -> None:
    assert len(e2e.pids) == 2 and all(_pid_alive(pid) for pid in e2e.pids)
    assert e2e.stack.alive()
    assert e2e.url.startswith("socket://127.0.0.1:")
    assert e2e.stack.board_url.startswith("/dev/pts/")  # the board serves on a pty
    assert e2e.stack.truth_url.startswith("socket://127.0.0.1:")  # and its observer port
    assert e2e.stack.info()["truth"] == e2e.stack.truth_url
    assert e2e.start_s < 20.0


def test_client_moves_100nm_and_1mm(e2e: _Fixture) -> None:
    """Both moves reached on the ground truth within SPEC §6's window before its timeout,
    and held there; the firmware's own state words agree."""
    with e2e.stack.positioner() as p, e2e.stack.truth_client() as truth:
        assert p.get_param("info.tick_hz") == pytest.approx(2000.0)
        start = p.position
        # 100 nm fine step: settles in ~10 ms (timeout 50.1 ms), overshoot ~15-40 nm at 2 kHz
        fine, silent = _judged(truth, p, start + 100e-9)
        assert abs(fine.final_error_nm) <= DEFAULT_WINDOW_M * 1e9
        assert fine.settle_time_ms is not None
        assert fine.settle_time_ms < (segment_timeout_s(100e-9) + silent) * 1e3
        assert fine.overshoot_nm < 60.0, fine
        err, errors = _truth_hold(truth, start + 100e-9)  # and it holds there, on truth
        assert err <= DEFAULT_WINDOW_M, errors
        st = p.status()
        assert abs(st.target_m - (start + 100e-9)) < 1e-12

        # 1 mm coarse move (stepping, then fine): ~0.57 s, timeout 2 d / v_max + 50 ms = 1.16 s
        target = start + 100e-9 + 1e-3
        coarse, silent = _judged(truth, p, target)
        assert abs(coarse.final_error_nm) <= DEFAULT_WINDOW_M * 1e9
        assert coarse.settle_time_ms is not None and coarse.move_time_ms is not None
        assert coarse.settle_time_ms < (segment_timeout_s(1e-3) + silent) * 1e3
        assert coarse.overshoot_nm < 2_000.0, coarse  # the last steps: at most ~10 of <= 180 nm
        # d / v_max over the move time the firmware had (without the silent time: the stage
        # parks at a lease's end while its firmware gets no CPU)
        assert (1e-3 / V_MAX_M_PER_S) / (coarse.move_time_ms * 1e-3 - silent) > 0.4, (coarse, silent)
        err, errors = _truth_hold(truth, target)
        assert err <= DEFAULT_WINDOW_M, errors
        st = _read_on_target(p)
        assert st.mode is Mode.AUTO and st.state == "on-target", st.as_dict()
        assert st.slip_events > 0  # it really stepped


def test_the_wall_clock_judge_starts_before_the_command_acts(e2e: _Fixture) -> None:
    """The judge's start on the wall clock is the command's instant mapped onto board time
    (host/sim/truth.py). It must never be late: on every step, each true position that moved
    by 3 nm or more from the start is later than the mapped instant, and the newest sample
    before the command is never after it. Nor absurdly early: that would only cost the
    controller settle time, but it is bounded by the truth's latency, so the median step
    moves within 20 ms of it here (~1.5 ms on an idle machine)."""
    with e2e.stack.positioner() as p, e2e.stack.truth_client() as truth:
        if p.status().mode == Mode.IDLE:
            p.set_mode("auto")
        home = p.status().target_m
        gaps, leads = [], []
        for k in range(12):
            target = home + (100e-9 if k % 2 == 0 else 0.0)
            end = time.monotonic() + 0.03
            while time.monotonic() < end:  # the last step settles; the judge keeps draining
                truth.poll(0.005)
            newest = truth.latest
            began = truth.board_time(truth.clock())
            assert newest is not None and began is not None
            p.move_to(target)
            moved = None
            end = time.monotonic() + 0.5
            while moved is None and time.monotonic() < end:
                moved = next((s.t_s for s in truth.poll(0.005) if abs(s.position_m - newest.position_m) >= 3e-9),
                             None)
            assert moved is not None, f"step {k} never moved 3 nm on truth"
            gaps.append(moved - began)
            leads.append(began - newest.t_s)
        assert min(gaps) > 0.0, gaps  # the motion never precedes the segment's start
        assert min(leads) >= 0.0, leads  # nor does the start precede the sample it starts from
        assert sorted(gaps)[len(gaps) // 2] < 20e-3, gaps


def test_stop_estop_refuses_a_move_then_clear(e2e: _Fixture) -> None:
    with e2e.stack.positioner() as p:
        if p.status().mode == Mode.IDLE:  # run alone, the stack is fresh: a stop then stays IDLE
            p.set_mode("auto")
        here = p.position
        p.stop()
        st = p.status()
        assert not st.moving and st.state in ("on-target", "holding")
        assert abs(st.position_m - here) < 50e-9

        p.estop()
        st = p.status()
        assert st.state == "estop" and "estop" in st.flag_names and st.fault
        with pytest.raises(CommandRefused) as refused:
            p.move_to(here + 1e-6)
        assert refused.value.code is ErrorCode.FAULT_ACTIVE
    # the CLI says the same in one line, exit 4 (refused; the firmware serves one host at a time:
    # the newest connection wins, so the client above has closed first)
    r = e2e.cli("move", "1um", "--rel", "--port", e2e.url)
    assert r.returncode == 4, r
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "FAULT_ACTIVE" in lines[0] and "Traceback" not in r.stderr
    r = e2e.cli("status", "--port", e2e.url, "--json")
    assert r.returncode == 0 and json.loads(r.stdout)["state"] == "estop"

    with e2e.stack.positioner() as p, e2e.stack.truth_client() as truth:
        p.clear()
        st = p.status()
        assert st.state == "idle" and not st.fault and st.mode is Mode.IDLE
        # moving again works after clear (the client re-enters AUTO): reached on truth
        again, _ = _judged(truth, p, st.position_m + 50e-9)
        assert abs(again.final_error_nm) <= DEFAULT_WINDOW_M * 1e9


def test_cli_move_status_param_against_the_stack(e2e: _Fixture) -> None:
    with e2e.stack.positioner() as p:
        base = p.status().target_m
    target = base + 200e-9
    r = e2e.cli("move", f"{target * 1e9:.3f}nm", "--port", e2e.url, "--json")
    assert r.returncode == 0, r.stderr
    data = json.loads(r.stdout)  # exactly one JSON object on stdout
    assert data["result"] == "on-target" and data["state"] == "on-target"
    assert abs(data["requested_target_m"] - target) < 1e-12
    assert abs(data["error_m"]) <= TOL_M
    assert data["elapsed_s"] < 1.0
    with e2e.stack.truth_client() as truth:  # the CLI's "on-target" is true on the truth too
        err, errors = _truth_hold(truth, target, 0.05)
        assert err <= DEFAULT_WINDOW_M, errors

    r = e2e.cli("move", "-50nm", "--rel", "--port", e2e.url)
    assert r.returncode == 0, r.stderr
    out = r.stdout.strip().splitlines()
    assert out[0].startswith("moving to") and out[-1].startswith("on target:")
    assert "\r" not in r.stdout  # not a terminal: plain lines, no carriage returns

    r = e2e.cli("status", "--port", e2e.url, "--json")
    assert r.returncode == 0, r.stderr
    st = json.loads(r.stdout)
    # one read of a holding axis: on target, or holding just outside the +-2 count window
    assert st["state"] in ("on-target", "holding") and st["mode"] == "auto", st
    assert ("on_target" in st["flags"]) == (st["state"] == "on-target")
    assert abs(st["target_m"] - (target - 50e-9)) < 1e-12
    assert abs(st["position_m"] - st["target_m"]) <= 2 * TOL_M
    for key in ("slip_events", "faults", "tick_overruns", "moves_done"):
        assert isinstance(st[key], int)

    r = e2e.cli("status", "--port", e2e.url)
    assert r.returncode == 0 and r.stdout.splitlines()[0].split()[0] == "state", r.stdout
    assert r.stdout.splitlines()[0].split()[1] in ("on-target", "holding")

    r = e2e.cli("param", "set", "ontarget.window", "3nm", "--port", e2e.url, "--json")
    assert r.returncode == 0, r.stderr
    assert json.loads(r.stdout)["value"] == pytest.approx(3e-9, rel=1e-6)
    r = e2e.cli("param", "set", "ontarget.window", "2.48nm", "--port", e2e.url)
    assert r.returncode == 0 and "2.48 nm" in r.stdout
    r = e2e.cli("param", "list", "--port", e2e.url, "--json")
    assert r.returncode == 0, r.stderr
    params = {q["name"]: q for q in json.loads(r.stdout)["params"]}
    assert params["info.tick_hz"]["value"] == pytest.approx(2000.0) and not params["info.tick_hz"]["writable"]
    assert params["fine.kp"]["unit"] == "V/m" and params["fine.kp"]["value"] > 0

    r = e2e.cli("stop", "--port", e2e.url)
    assert r.returncode == 0 and r.stdout.startswith("stopped:")


def test_cli_record_writes_a_csv_of_a_step_response(e2e: _Fixture) -> None:
    out = e2e.tmp / "step.csv"
    with e2e.stack.positioner() as p:
        # run alone, the stack is fresh and IDLE, where a relative move starts from the noisy
        # present position, not from the status's target (0): hold first, then the base is exact
        if p.status().mode == Mode.IDLE:
            p.set_mode("auto")
        base = p.status().target_m
    r = e2e.cli("record", "--seconds", "1s", "--rate", "500Hz", "--move", "100nm", "--rel", str(out),
                "--port", e2e.url, "--json")
    assert r.returncode == 0, r.stderr
    summary = json.loads(r.stdout)
    text = out.read_text()
    meta = {}
    for line in text.splitlines():
        if line.startswith("# "):
            key, _, value = line[2:].partition(": ")
            meta[key] = value
    assert meta["url"] == e2e.url and meta["rate_hz"] == "500"
    assert meta["param info.tick_hz"].startswith("2000") and meta["param fine.kp"].endswith("V/m")
    assert "param ontarget.window" in meta and "start_utc" in meta
    rows = list(csv.DictReader(line for line in text.splitlines() if not line.startswith("#")))
    assert list(rows[0]) == ["time_s", "position_m", "target_m", "voltage_v", "mode"]
    t = [float(row["time_s"]) for row in rows]
    x = [float(row["position_m"]) for row in rows]
    target = [float(row["target_m"]) for row in rows]
    assert len(rows) == summary["samples"]
    assert t[0] == 0.0 and all(b > a for a, b in zip(t, t[1:], strict=False))  # unwrapped, monotonic
    assert 0.85 <= t[-1] <= 1.25  # firmware time over ~1 s of wall clock
    # the rate asked for: 500 Hz, never more; telemetry is unreliable (latest wins), and a
    # firmware that gets no CPU sends nothing meanwhile and resumes without a burst. So the
    # floor is over the time it ran: the recording less its holes (gaps over 3 periods, as
    # its own time stamps show them; 10-20 ms each on a host whose hypervisor takes back
    # CPU time), at least 80 % of the samples that time holds
    assert len(rows) <= 1.05 * 500
    gaps = [b - a for a, b in zip(t, t[1:], strict=False)]
    ran_s = t[-1] - sum(g for g in gaps if g > 6e-3)
    assert ran_s > 0.3, (ran_s, t[-1])
    assert len(rows) >= 0.8 * ran_s * 500, (len(rows), ran_s)
    intervals = sorted(gaps)
    assert intervals[len(intervals) // 2] == pytest.approx(2e-3, abs=0.3e-3)  # median period
    # before the move: the old target; after: old + 100 nm, reached and held
    assert abs(target[0] - base) < 1e-12
    assert abs(target[-1] - (base + 100e-9)) < 1e-12
    # "held": every sample from 0.2 s after the move's first sample on (the move comes at 0.1 s
    # of the 1 s recording, so that is ~0.7 s of samples). Counted from the move, not back from
    # the end: a hole in the stream's last 0.2 s on a loaded host left 18 samples there in CI
    t_move = next(tt for tt, ti in zip(t, target, strict=True) if ti != target[0])
    tail = sorted(abs(xi - ti) for xi, ti, tt in zip(x, target, t, strict=True) if tt >= t_move + 0.2)
    assert len(tail) >= 20, (len(tail), ran_s, t_move)
    assert tail[len(tail) // 2] <= TOL_M, tail  # median: held on target
    # never far off: a fine range re-centring step (one sawtooth period, <= 180 nm) may
    # fall in this window when the +100 nm move ends at the edge of the fine reach
    assert tail[-1] <= 300e-9, tail
    assert {row["mode"] for row in rows} <= {"auto", "fine", "coarse"}


def test_sigterm_during_record_keeps_a_valid_file_marked_interrupted(e2e: _Fixture) -> None:
    out = e2e.tmp / "term.csv"
    out.write_text("an earlier recording\n")
    proc = subprocess.Popen([sys.executable, "-m", "host.cli", "record", "--seconds", "20s", "--rate", "200Hz",
                             str(out), "--port", e2e.url], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            text=True, env=e2e.env(), cwd=REPO)
    try:
        # recording: it has switched the stream on (its SIGTERM handler is in place by then);
        # a fixed sleep once sent the signal before that on a loaded machine
        with e2e.stack.positioner() as p:
            deadline = time.monotonic() + 30.0
            while p.get_param("telemetry.rate_hz") != 200.0 and proc.poll() is None:
                assert time.monotonic() < deadline, "record never started streaming"
                time.sleep(0.05)
        time.sleep(0.5)  # ~100 samples at 200 Hz
        proc.send_signal(signal.SIGTERM)
        stdout, err = proc.communicate(timeout=15.0)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate()
    assert proc.returncode == 143, err
    text = out.read_text()
    assert "# interrupted: yes (SIGTERM)" in text and "an earlier recording" not in text
    rows = [line for line in text.splitlines() if line and not line.startswith("#")]
    assert rows[0] == "time_s,position_m,target_m,voltage_v,mode" and len(rows) > 20
    assert not list(e2e.tmp.glob(".term.csv.*"))  # no temporary left behind


def _sigint_default() -> None:
    """In the child, before exec: Ctrl-C as a terminal delivers it. A test run started in
    the background of a non-interactive shell inherits SIGINT ignored, and Python then
    installs no KeyboardInterrupt handler, so the Ctrl-C tests would test nothing."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _read_until(proc: subprocess.Popen[str], marker: str, timeout: float) -> str:
    assert proc.stdout is not None
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    seen = ""
    deadline = time.monotonic() + timeout
    try:
        while marker not in seen and time.monotonic() < deadline:
            if sel.select(timeout=0.1):
                chunk = os.read(proc.stdout.fileno(), 4096).decode()
                if not chunk:
                    break
                seen += chunk
    finally:
        sel.close()
    return seen


def test_cli_watch_streams_until_ctrl_c_and_restores_the_rate(e2e: _Fixture) -> None:
    r = e2e.cli("watch", "--rate", "20Hz", "--seconds", "0.5s", "--json", "--port", e2e.url)
    assert r.returncode == 0, r.stderr
    samples = [json.loads(line) for line in r.stdout.splitlines()]
    assert 5 <= len(samples) <= 14  # 20 Hz for 0.5 s
    assert all(b["time_s"] > a["time_s"] for a, b in zip(samples, samples[1:], strict=False))
    proc = subprocess.Popen([sys.executable, "-m", "host.cli", "watch", "--rate", "50Hz", "--port", e2e.url],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=e2e.env(), cwd=REPO,
                            preexec_fn=_sigint_default)
    try:
        seen = _read_until(proc, " V ", timeout=15.0)
        proc.send_signal(signal.SIGINT)
        _, err = proc.communicate(timeout=10.0)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate()
    # Ctrl-C ends watch with 130, as the README says of every Ctrl-C (it was 0), quietly
    assert proc.returncode == 130 and err == "", (proc.returncode, err)
    assert " V " in seen and " s " in seen
    lines = seen.splitlines()  # a header names the stream and the columns
    assert lines[0].startswith("# socket://") and "telemetry at 50 Hz" in lines[0]
    assert lines[1].split() == ["time", "position", "error", "voltage", "mode"]
    with e2e.stack.positioner() as p:
        assert p.get_param("telemetry.rate_hz") == 0.0  # the stream was switched off again


@pytest.mark.parametrize(("sig", "status", "word"), [(signal.SIGINT, 130, "interrupted"),
                                                     (signal.SIGTERM, 143, "terminated")])
def test_ctrl_c_or_sigterm_during_a_cli_move_stops_the_axis(e2e: _Fixture, sig: signal.Signals, status: int,
                                                            word: str) -> None:
    """Ctrl-C, or SIGTERM (a supervisor or `kill`: `move` once ignored it, the axis kept going)."""
    with e2e.stack.positioner() as p:
        start = p.status().target_m
    goal = start + 5e-3  # ~3 s of stepping: certainly still moving when Ctrl-C comes
    proc = subprocess.Popen([sys.executable, "-m", "host.cli", "move", f"{goal * 1e3:.6f}mm", "--port", e2e.url],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=e2e.env(), cwd=REPO,
                            preexec_fn=_sigint_default)
    try:
        seen = _read_until(proc, "moving to", timeout=15.0)
        if "moving to" in seen:
            time.sleep(0.4)
            proc.send_signal(sig)
        _, err = proc.communicate(timeout=10.0)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.communicate()  # reap it and close its pipes whatever happened
    assert "moving to" in seen, (seen, err)
    assert proc.returncode == status, err
    lines = err.strip().splitlines()
    assert len(lines) == 1 and word in lines[0] and "STOP" in lines[0]
    with e2e.stack.positioner() as p:
        time.sleep(0.05)  # a running sawtooth ends its period first
        a = p.status()
        time.sleep(0.2)
        b = p.status()
    assert not a.moving and not b.moving, (a.as_dict(), b.as_dict())
    assert start + 10e-6 < b.position_m < goal - 0.5e-3  # it moved, and stopped well short of the goal
    assert abs(b.position_m - a.position_m) < 100e-9  # and it holds


@pytest.mark.wallclock
def test_move_status_updates_itself_and_a_wait_timeout_stops_the_axis(e2e: _Fixture) -> None:
    """Issue 12: `while not mv.done` once spun forever (done changed only in poll()); a
    `wait` timeout left the axis moving. Judged on truth."""
    with e2e.stack.positioner() as p, e2e.stack.truth_client() as truth:
        start = p.status().target_m
        mv = p.move_to(start + 1e-3)
        deadline = time.monotonic() + 15.0
        while not mv.done:
            assert time.monotonic() < deadline, "done never became true"
        assert mv.error is None and mv.on_target and mv.final is not None
        truth.poll()  # drop the samples of the move: judge the hold
        err, _ = _truth_hold(truth, start + 1e-3, 0.05)
        assert err <= DEFAULT_WINDOW_M
        assert round(mv.final.position_m, 10) == mv.final.position_m  # no float noise: 0.1 nm digits

        far = p.move_to(start)  # 1 mm back: ~0.6 s; 50 ms is not enough
        with pytest.raises(MoveTimeout, match="the axis was stopped"):
            far.wait(0.05)
        time.sleep(0.3)
        st = p.status()
        assert not st.moving
        truth.poll()
        x1 = _truth_hold(truth, start, 0.05)[0]
        time.sleep(0.3)
        x2 = _truth_hold(truth, start, 0.05)[0]
        assert 0.5e-3 < x1 < 1e-3 and abs(x2 - x1) < 400e-9  # stopped well short, and stays there


def test_bad_client_input_is_in_the_exception_tree(e2e: _Fixture) -> None:
    from host.client import InvalidArgument, PositionerError

    with e2e.stack.positioner() as p:
        for bad in (lambda: p.move_to("1 parsec"), lambda: p.move_by(1.0), lambda: p.set_param("fine.kp", -1),
                    lambda: p.set_param("no.such", 1), lambda: p.set_mode("warp")):
            with pytest.raises(InvalidArgument) as exc:
                bad()
            assert isinstance(exc.value, PositionerError) and isinstance(exc.value, ValueError)


def test_killing_the_stack_leaves_nothing_behind(e2e: _Fixture) -> None:
    """Last: stop the stack; its processes, our pipes/ptys/sockets and the port are gone."""
    host, _, port = e2e.url[len("socket://"):].rpartition(":")
    assert e2e.stack.alive()
    e2e.stack.stop()
    e2e.stack.stop()  # idempotent
    assert not any(_pid_alive(pid) for pid in e2e.pids), e2e.pids
    assert not (_children(os.getpid()) - e2e.children_before), "child processes left behind"
    leaked = _own_fds() - e2e.fds_before
    assert not leaked, _fd_targets(leaked)
    with socket.socket() as s, pytest.raises(ConnectionRefusedError):
        s.settimeout(1.0)
        s.connect((host, int(port)))
    truth_host, _, truth_port = e2e.truth_url[len("socket://"):].rpartition(":")
    with socket.socket() as s, pytest.raises(ConnectionRefusedError):  # the observer port too
        s.settimeout(1.0)
        s.connect((truth_host, int(truth_port)))

