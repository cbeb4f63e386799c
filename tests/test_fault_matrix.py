"""The fault matrix across real processes (issue 10, item 8): SIGKILL and SIGSTOP of the
firmware, the board and a client, mid-hold and mid-coarse-move, and access from a second
user id. Every verdict on motion comes from the board's ground truth (its observer port,
SPEC §6), never from the firmware's flags. Wall-clock processes on loopback, each case
bounded to a few seconds; the bounds are the physics' (a drive lease of 100 periods of at
most 180 nm steps, the stage's sub-step deflection of <= 142 nm at 150 V), not timing.
"""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import pytest

from host.client import CommandRefused, ConnectionFailed, Positioner
from host.sim.truth import TruthClient, TruthSample
from host.stack.processes import Stack
from protocol.enums import ErrorCode, StatusFlag

REPO = Path(__file__).resolve().parent.parent
#: blind travel the issue allows after the controller is gone (the lease gives <= 18 um)
BLIND_M = 20e-6
#: what a hold may move when its DC level is ramped to 0 V (the sub-step deflection, no step)
RELEASE_M = 200e-9
#: an allowance for the steps between the reading of ``here`` and the fault taking hold
#: (30 um: ~17 ms at the stage's 1.8 mm/s; the old inline constant was 200 um/s x 150 ms)
LAG_M = 200e-6 * 0.15


def _allowed(when: str) -> float:
    """The travel a fault may leave: the lease's blind travel mid-coarse, the release mid-hold."""
    return BLIND_M + LAG_M if when == "coarse" else RELEASE_M


def _latest(truth: TruthClient, wait_s: float = 0.3) -> float:
    """The newest true position after draining ``wait_s`` of the stream (m)."""
    end = time.monotonic() + wait_s
    while time.monotonic() < end:
        truth.poll(0.01)
    assert truth.latest is not None, "no ground truth"
    return truth.latest.position_m


def _median_error(truth: TruthClient, goal_m: float, seconds: float = 0.2) -> float:
    """Median |true position - goal| over the last ``seconds`` of board time (m): a hold
    judged on truth, robust to the tails of a non-real-time firmware on a loaded machine
    (issue 11). The present hold, not the past: a judge that read nothing for a while (the
    garbage test sends 10 MB first) finds seconds of old samples queued (the board keeps up
    to 64 KiB for a slow observer, the kernel more), delivered faster than real time as it
    drains; once in CI under two burners they were the settling just after the move. So
    read until the stream is live (a 50 ms read spans no more board time than a live stream
    would), then judge the samples within ``seconds`` of the newest."""
    truth.poll()
    samples: list[TruthSample] = []
    start = time.monotonic()
    live_since: float | None = None
    while live_since is None or time.monotonic() - live_since < seconds or len(samples) < 20:
        assert time.monotonic() - start < seconds + 5.0, "ground truth too slow, or never live"
        t0 = time.monotonic()
        chunk: list[TruthSample] = []
        while time.monotonic() - t0 < 0.05:
            chunk += truth.poll(0.01)
        samples += chunk
        if live_since is None and chunk and chunk[-1].t_s - chunk[0].t_s <= 1.5 * (time.monotonic() - t0) + 1e-3:
            live_since = time.monotonic()
    newest = samples[-1].t_s
    errors = [abs(s.position_m - goal_m) for s in samples if s.t_s >= newest - seconds]
    return sorted(errors)[len(errors) // 2]


WINDOW_M = 2.48e-9


def _span(truth: TruthClient, seconds: float) -> float:
    """Peak-to-peak true position over ``seconds`` of the stream (m)."""
    xs: list[float] = []
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        xs += [s.position_m for s in truth.poll(0.01)]
    assert len(xs) > 10, len(xs)
    return max(xs) - min(xs)


@contextmanager
def _running() -> Iterator[Stack]:
    s = Stack()
    s.start()
    try:
        yield s
    finally:
        for child in (s.firmware, s.board):  # a SIGSTOPped child must be woken to be stopped
            if child is not None and child.proc.poll() is None:
                os.kill(child.proc.pid, signal.SIGCONT)
        s.stop()
    assert not s.alive()


@pytest.fixture
def fresh() -> Iterator[Stack]:
    """A stack of its own (for the cases that kill one of its processes)."""
    with _running() as s:
        yield s


@pytest.fixture(scope="module")
def _shared() -> Iterator[Stack]:
    with _running() as s:
        yield s


@pytest.fixture
def stack(_shared: Stack) -> Stack:
    """The module's stack, for the cases it survives; each starts without a fault."""
    assert _shared.alive()
    with _shared.positioner() as p:
        if p.status().fault:
            p.clear()
    return _shared


def _clear_and_move_again(p: Positioner, truth: TruthClient) -> None:
    """The way back from a latched fault: clear, then a 300 nm move is reached on truth."""
    p.clear()
    goal = _latest(truth, 0.05) + 300e-9
    p.move_to(goal).wait(10)
    assert _median_error(truth, goal) <= WINDOW_M


def _start_coarse(p: Positioner, truth: TruthClient) -> float:
    """Start a 5 mm move and return the true position 150 ms into it (stepping)."""
    p.move_by("5mm")
    x = _latest(truth, 0.15)
    assert truth.latest is not None
    return x


@pytest.mark.wallclock
@pytest.mark.parametrize("when", ["hold", "coarse"])
def test_firmware_sigkill_the_board_stops_alone(fresh: Stack, when: str) -> None:
    stack = fresh
    with stack.positioner() as p, TruthClient(stack.truth_url) as truth:
        start = _latest(truth, 0.05)
        p.move_to("150nm").wait(10)
        here = _start_coarse(p, truth) if when == "coarse" else _latest(truth)
        assert stack.firmware is not None
        os.kill(stack.firmware.proc.pid, signal.SIGKILL)
        x_kill = _latest(truth, 1.0)  # the lease (coarse) or the board's 0.3 s watchdog (hold)
        print(f"FIGURE firmware SIGKILL mid-{when}: {abs(x_kill - here) * 1e9:.0f} nm after the kill")
        if when == "coarse":
            assert here - start > 20e-6  # it was stepping
        assert abs(x_kill - here) <= _allowed(when)
        assert _span(truth, 0.5) < RELEASE_M  # and then nothing moves: no stepping, no slip


@pytest.mark.wallclock
@pytest.mark.parametrize("when", ["hold", "coarse"])
def test_firmware_sigstop_then_sigcont_never_resumes_silently(stack: Stack, when: str) -> None:
    assert stack.firmware is not None
    pid = stack.firmware.proc.pid
    with stack.positioner() as p, TruthClient(stack.truth_url) as truth:
        p.move_to("150nm").wait(10)
        here = _start_coarse(p, truth) if when == "coarse" else _latest(truth)
        os.kill(pid, signal.SIGSTOP)
        try:
            x_stopped = _latest(truth, 1.0)  # longer than the board's 0.3 s watchdog
        finally:
            os.kill(pid, signal.SIGCONT)
        travel = abs(x_stopped - here)
        print(f"FIGURE firmware SIGSTOP 1 s mid-{when}: {travel * 1e9:.0f} nm")
        assert travel <= _allowed(when), travel
        time.sleep(0.3)
        st = p.status()  # the firmware came back and says why it will not go on
        assert st.fault and st.flags & StatusFlag.BOARD_FAULT and st.last_error is ErrorCode.BOARD_FAULT, st
        assert _span(truth, 0.5) < RELEASE_M  # no silent resume
        with pytest.raises(CommandRefused) as refused:
            p.move_by("1um")
        assert refused.value.code is ErrorCode.FAULT_ACTIVE and "BOARD_FAULT" in str(refused.value)
        _clear_and_move_again(p, truth)


@pytest.mark.wallclock
@pytest.mark.parametrize("when", ["hold", "coarse"])
def test_board_sigstop_the_firmware_faults_board_lost(stack: Stack, when: str) -> None:
    assert stack.board is not None
    pid = stack.board.proc.pid
    with stack.positioner() as p, TruthClient(stack.truth_url) as truth:
        p.move_to("150nm").wait(10)
        here = _start_coarse(p, truth) if when == "coarse" else _latest(truth)
        os.kill(pid, signal.SIGSTOP)
        try:
            time.sleep(0.6)
            st = p.status()  # the firmware noticed within its 0.2 s board watchdog
            assert st.fault and st.fault_reason == "BOARD_LOST" and st.last_error is ErrorCode.BOARD_LOST, st
        finally:
            os.kill(pid, signal.SIGCONT)
        x_back = _latest(truth, 0.5)  # the board catches up its time with the commands it missed
        travel = abs(x_back - here)
        print(f"FIGURE board SIGSTOP 0.6 s mid-{when}: {travel * 1e9:.0f} nm")
        assert travel <= _allowed(when), travel
        assert _span(truth, 0.5) < RELEASE_M
        assert p.status().fault  # latched: never resumed by the board's return
        _clear_and_move_again(p, truth)


@pytest.mark.wallclock
def test_a_client_killed_mid_move_stops_the_stage_and_no_wait_detaches(stack: Stack, tmp_path: Path) -> None:
    """The host watchdog of client moves: the client that commanded a move dies (SIGKILL:
    the kernel closes its socket) and the firmware stops the move. ``--no-wait`` releases
    control first, so its move goes on to the target."""
    env = stack.client_env() | {"STICKSLIP_STATE": str(tmp_path / "none.json")}
    with TruthClient(stack.truth_url) as truth:
        start = _latest(truth, 0.05)
        proc = subprocess.Popen([sys.executable, "-m", "host.cli", "move", "5mm", "--rel"], env=env, cwd=REPO,
                                stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        try:
            assert proc.stdout is not None
            line = proc.stdout.readline()  # "moving to ..." once the move is under way
            assert line.startswith("moving to"), line + proc.communicate(timeout=10)[1]
            time.sleep(0.2)
            proc.kill()
        finally:
            proc.communicate(timeout=10)
        x_kill = _latest(truth, 0.3)
        print(f"FIGURE client SIGKILL mid-move: stopped at +{(x_kill - start) * 1e6:.1f} um of +5 mm")
        assert x_kill - start > 20e-6  # it was stepping
        assert x_kill - start < 2e-3  # and it stopped far short of +5 mm
        # stopped, holding: at most the hold's one re-centring step (<= 180 nm) and the fine
        # loop's settling, never the 5 mm it was sent for
        assert _span(truth, 0.5) < 2 * 200e-9
        with stack.positioner() as p:
            st = p.status()
            assert not st.moving and not st.fault

        run = subprocess.run([sys.executable, "-m", "host.cli", "move", "300um", "--rel", "--no-wait", "--json"],
                             env=env, cwd=REPO, capture_output=True, text=True, timeout=30)
        assert run.returncode == 0 and json.loads(run.stdout)["result"] == "started", run.stderr
        goal = json.loads(run.stdout)["requested_target_m"]  # 300 um from where the firmware held
        assert abs(goal - (x_kill + 300e-6)) < 1e-6
        deadline = time.monotonic() + 10
        while abs(_latest(truth, 0.1) - goal) > 10e-9 and time.monotonic() < deadline:
            pass
        assert _median_error(truth, goal) <= WINDOW_M  # the detached move reached, on truth


@pytest.mark.wallclock
def test_take_over_tells_the_old_client_and_control_is_single(stack: Stack, tmp_path: Path) -> None:
    env = stack.client_env() | {"STICKSLIP_STATE": str(tmp_path / "none.json")}
    with stack.positioner() as a, TruthClient(stack.truth_url) as truth:
        a.move_to("150nm").wait(10)  # a controls
        refused = subprocess.run([sys.executable, "-m", "host.cli", "move", "1um"], env=env, cwd=REPO,
                                 capture_output=True, text=True, timeout=30)
        assert refused.returncode == 4 and "CONTROL_HELD" in refused.stderr and "--take-over" in refused.stderr
        assert len(refused.stderr.strip().splitlines()) == 1
        taken = subprocess.run([sys.executable, "-m", "host.cli", "move", "1um", "--take-over"], env=env,
                               cwd=REPO, capture_output=True, text=True, timeout=30)
        assert taken.returncode == 0, taken.stderr
        assert _median_error(truth, 1e-6) <= WINDOW_M
        st = a.status()
        assert "taken over" in a.control_lost and a.access.name == "OBSERVER" and st.on_target
        # the CLI has gone, so control is free again: a's next command takes it back
        a.move_to("500nm").wait(10)
        assert a.access.name == "CONTROLLER" and _median_error(truth, 500e-9) <= WINDOW_M


@pytest.mark.wallclock
def test_a_client_moving_is_told_when_another_takes_over(stack: Stack, tmp_path: Path) -> None:
    env = stack.client_env() | {"STICKSLIP_STATE": str(tmp_path / "none.json")}
    proc = subprocess.Popen([sys.executable, "-m", "host.cli", "move", "2mm", "--rel"], env=env, cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert line.startswith("moving to"), line + proc.communicate(timeout=10)[1]
        with stack.positioner(take_over=True) as b:
            b.stop()
            _, err = proc.communicate(timeout=20)
            assert proc.returncode == 1 and "taken over by another client" in err, err
            assert len(err.strip().splitlines()) == 1 and "Traceback" not in err
            assert not b.status().moving
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()


@pytest.mark.wallclock
def test_ten_megabytes_of_garbage_into_the_observer_port_leave_the_hold_alone(stack: Stack) -> None:
    """The board's other port (its simulation-only observer port): 10 MB of random bytes
    with valid frames among them, from a client that reads nothing. The board reads and
    drops it without starving its own loop: no watchdog trip, the hold kept on truth."""
    import random
    import socket

    from protocol.framing import encode_frame

    with stack.positioner() as p, TruthClient(stack.truth_url) as truth:
        p.move_to("150nm").wait(10)
        goal = p.status().target_m
        rng = random.Random(11)
        garbage = bytearray(rng.randbytes(10 * 1024 * 1024))
        for at in range(0, len(garbage) - 16, 4096):  # DRIVE_DC frames hidden in it: not for this port
            frame = encode_frame(at & 0xFF, 5, bytes(8))
            garbage[at:at + len(frame)] = frame
        host, _, port = stack.truth_url[len("socket://"):].rpartition(":")
        sent = 0
        with socket.create_connection((host, int(port)), timeout=2.0) as sock:
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 4096)
            view = memoryview(garbage)
            end = time.monotonic() + 30.0
            while view and time.monotonic() < end:
                try:
                    n = sock.send(view[:65536])
                except TimeoutError:
                    continue
                except OSError:
                    break  # the board may drop a peer that sends junk: also fine
                sent += n
                view = view[n:]
        assert sent == len(garbage), sent  # all of it was taken (read and dropped), not refused
        st = p.status()
        assert not st.fault and not st.flags & (StatusFlag.BOARD_FAULT | StatusFlag.BOARD_WATCHDOG), st
        assert _median_error(truth, goal, 0.3) <= WINDOW_M  # the judge's own link still works too


_AS_NOBODY = """
import socket, sys, time
host, port, frames = sys.argv[1], int(sys.argv[2]), bytes.fromhex(sys.argv[3])
try:
    open(sys.argv[4]).read()
    print("READ-STATE")
except OSError as exc:
    print("NO-STATE", type(exc).__name__)
s = socket.create_connection((host, port), timeout=2)
s.sendall(frames)
got, end = b"", time.monotonic() + 1.5
s.settimeout(0.1)
while time.monotonic() < end:
    try:
        chunk = s.recv(4096)
    except (TimeoutError, socket.timeout):
        continue
    if not chunk:
        print("EOF")
        break
    got += chunk
print("RX", got.hex())
"""


@pytest.mark.wallclock
def test_no_token_a_wrong_token_or_another_user_cannot_move_or_configure(stack: Stack, tmp_path: Path) -> None:
    from host.stack.state import format_token
    from protocol.framing import Deframer
    from protocol.handshake import identity_message, local_identity
    from protocol.messages import Message, Role, decode_frame, frame_message, make

    with stack.positioner() as owner, TruthClient(stack.truth_url) as truth:
        owner.move_to("150nm").wait(10)
        kp = owner.get_param("fine.kp")
        owner.release()
        here = owner.status().target_m
        assert stack.token is not None
        wrong = stack.token ^ 0x5A5A

        # a client without the token, or with a wrong one, is refused by name (exit 3)
        with pytest.raises(ConnectionFailed, match="TOKEN_REQUIRED"):
            Positioner(stack.host_url, token=wrong)
        env = {k: v for k, v in os.environ.items() if k not in ("STICKSLIP_TOKEN", "STICKSLIP_PORT")}
        env["STICKSLIP_STATE"] = str(tmp_path / "none.json")
        for extra in ({}, {"STICKSLIP_TOKEN": format_token(wrong)}):
            run = subprocess.run([sys.executable, "-m", "host.cli", "move", "1um", "--port", stack.host_url],
                                 env=env | extra, cwd=REPO, capture_output=True, text=True, timeout=30)
            assert run.returncode == 3 and "TOKEN_REQUIRED" in run.stderr, run.stderr
            assert len(run.stderr.strip().splitlines()) == 1 and "Traceback" not in run.stderr

        # raw frames: every command refused TOKEN_REQUIRED; a wrong SESSION closes the connection
        hello = identity_message(local_identity(Role.HOST), reply=False, seq=1)
        commands = [make("SET_MODE", mode=4, seq=0), make("OPEN_LOOP_DC", volts=100.0, ramp_time=0.0, seq=1),
                    make("SET_PARAM", param_id=4, value=0.0, seq=2), make("MOVE_ABS", position=1e-3, seq=3),
                    make("SESSION", token_lo=wrong & 0xFFFFFFFF, token_hi=wrong >> 32, request=2, seq=4),
                    make("MOVE_ABS", position=1e-3, seq=5)]
        frames = b"".join(frame_message(m) for m in (hello, *commands))
        state = tmp_path / "state.json"  # the owner's state file, as `up` writes it
        from host.files import write_atomically

        write_atomically(state, json.dumps({"token": format_token(stack.token)}), mode=0o600)
        host, _, port = stack.host_url[len("socket://"):].rpartition(":")
        runs = [[sys.executable, "-c", _AS_NOBODY, host, port, frames.hex(), str(state)]]
        can_drop = os.geteuid() == 0 and shutil.which("setpriv") and Path("/usr/bin/python3").exists()
        if can_drop:  # a second user id: nobody, who cannot read the 0600 state file
            runs.append(["setpriv", "--reuid=65534", "--regid=65534", "--clear-groups", "/usr/bin/python3", "-c",
                         _AS_NOBODY, host, port, frames.hex(), str(state)])
        for argv in runs:
            out = subprocess.run(argv, capture_output=True, text=True, timeout=30).stdout.split("\n")
            rx = bytes.fromhex(next(line for line in out if line.startswith("RX"))[3:].strip())
            answers = [m for m in Deframer(decode_frame).feed(rx) if isinstance(m, Message)]
            nacks = [(a["ref_id"], ErrorCode(a["error"])) for a in answers if a.name == "NACK"]
            assert nacks == [(18, ErrorCode.TOKEN_REQUIRED), (19, ErrorCode.TOKEN_REQUIRED),
                             (23, ErrorCode.TOKEN_REQUIRED), (13, ErrorCode.TOKEN_REQUIRED),
                             (32, ErrorCode.TOKEN_REQUIRED)], answers
            assert "EOF" in out  # closed after the wrong token: the last MOVE_ABS was never read
            assert not any(a.name == "ACK" for a in answers)
            if argv[0] == "setpriv":
                assert "NO-STATE PermissionError" in out, out
        # nothing moved, nothing changed
        assert _median_error(truth, here) <= WINDOW_M
        st = owner.status()
        assert owner.get_param("fine.kp") == kp and owner.get_param("fine.rate_limit_enabled") == 1.0
        assert st.mode.name == "AUTO" and not st.fault
        if not can_drop:
            pytest.skip("a second user id needs root, setpriv and /usr/bin/python3 (the same-user checks passed)")
