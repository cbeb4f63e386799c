"""The judge's ground truth across processes: the board's simulation-only observer port
(virtual_board.observer.TruthStream) and its client (host.sim.truth.TruthClient).

What must hold: the stream's position equals the board's own ``sample().position_m`` to
the field's resolution (0.1 nm, so within half of it), its time is board time to the us,
one sample per period of board time, taken at the firmware's ADVANCE instants, without an
interferometer noise draw (a seeded run is unchanged), and a judge that stops reading
never stalls the board.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from typing import Any

import pytest

from host.sim.metrics import DEFAULT_WINDOW_M
from host.sim.truth import TruthClient, TruthError, TruthSample, judge_move
from protocol.links.inprocess import InProcessLink
from protocol.messages import BY_NAME, POSITION_SCALE_M, Direction, Role
from protocol.peer import Peer
from virtual_board import VirtualBoard
from virtual_board.observer import DEFAULT_PERIOD_S, TruthStream
from virtual_board.server import BoardServer

#: half a count of the BOARD_TRUTH position field (0.1 nm): rounding, plus float slack
HALF_LSB_M = 0.5 * POSITION_SCALE_M + 1e-15
TICK_S = 50e-6  # a 20 kHz firmware's ADVANCE spacing


def _connect(stream: TruthStream, **kwargs: Any) -> TruthClient:
    """A TruthClient on ``stream``: the board side is serviced from a thread only for the
    handshake (TruthClient blocks until the board answers), then the test drives it."""
    done = threading.Event()

    def service() -> None:
        while not done.is_set():
            stream.service()
            time.sleep(0.001)

    thread = threading.Thread(target=service, name="truth-handshake")
    thread.start()
    try:
        return TruthClient(stream.url, **kwargs)
    finally:
        done.set()
        thread.join()


@pytest.fixture
def observed() -> Iterator[tuple[VirtualBoard, TruthStream, TruthClient]]:
    board = VirtualBoard(seed=7)
    with TruthStream() as stream:
        client = _connect(stream)
        try:
            yield board, stream, client
        finally:
            client.close()


def _collect(client: TruthClient, n: int, within_s: float = 5.0) -> list[TruthSample]:
    """At least ``n`` samples, or what arrived within ``within_s``."""
    out: list[TruthSample] = []
    deadline = time.monotonic() + within_s
    while len(out) < n and time.monotonic() < deadline:
        out += client.poll(0.05)
    return out


def _drain(client: TruthClient, quiet_s: float = 0.3) -> list[TruthSample]:
    """Everything that arrives until the link has been quiet for ``quiet_s``."""
    out: list[TruthSample] = []
    while batch := client.poll(quiet_s):
        out += batch
    return out


def test_the_message_is_simulation_only_and_fits_a_can_frame() -> None:
    spec = BY_NAME["BOARD_TRUTH"]
    assert spec.id == 31 and spec.size == 8
    assert spec.direction is Direction.BOARD_TO_OBSERVER and spec.direction.simulation_only
    silence = BY_NAME["BOARD_SILENCE"]
    assert silence.size == 8 and silence.direction is Direction.BOARD_TO_OBSERVER
    assert not any(m.direction.simulation_only for m in BY_NAME.values()
                   if m.name not in ("BOARD_TRUTH", "BOARD_SILENCE"))
    assert "Simulation only" in spec.doc and "firmware never uses it" in spec.doc
    assert "Simulation only" in silence.doc


def test_stream_position_equals_the_boards_own_sample(observed: tuple[VirtualBoard, TruthStream,
                                                                      TruthClient]) -> None:
    """A sawtooth (slips: w moves) then a DC ramp (x_sub moves): each streamed sample is the
    board's true position at that instant to 0.05 nm, and its time to 1 us."""
    board, stream, client = observed
    assert stream.connected
    expected: list[tuple[float, float]] = []
    board.drive_sawtooth(120.0, 2_000.0)
    t = 0.0
    for k in range(1, 201):  # 10 ms of 50 us ticks: 20 sawtooth periods, 20 samples
        if k == 120:
            board.drive_dc(40.0, 1e-3)
        t = k * TICK_S
        board.advance_to(t)
        before = stream.sent
        stream.offer(board)
        if stream.sent > before:
            expected.append((board.t_s, board.sample().position_m))
    got = _collect(client, len(expected))
    assert len(expected) == round(10e-3 / DEFAULT_PERIOD_S) == 20
    assert len(got) == len(expected)
    for (t_s, x), (gt, gx, _) in zip(expected, got, strict=True):
        assert gt == pytest.approx(round(t_s * 1e6) * 1e-6, abs=1e-12)
        assert abs(gx - x) <= HALF_LSB_M, (t_s, gx, x)
    # it really moved: sawtooth steps of ~130 nm, and the stream saw them
    assert got[-1][1] - got[0][1] > 1e-6
    # one sample per period of board time
    gaps = {round((b[0] - a[0]) * 1e6) for a, b in zip(got, got[1:], strict=False)}
    assert gaps == {round(DEFAULT_PERIOD_S * 1e6)}


def test_streaming_takes_no_noise_draw() -> None:
    """The observer reads w and x_sub: the interferometer's seeded sequence is the same
    with and without it (a seeded lock-step run stays bit-identical)."""
    def readings(stream: TruthStream | None) -> list[int]:
        board = VirtualBoard(seed=3)
        board.drive_dc(30.0, 1e-3)
        out = []
        for k in range(1, 41):
            board.advance_to(k * TICK_S)
            if stream is not None:
                stream.offer(board)
            out.append(board.read()[0])
        return out

    with TruthStream(period_s=TICK_S) as stream:
        client = _connect(stream)
        try:
            observed = readings(stream)
            assert len(_collect(client, 40)) == 40
        finally:
            client.close()
    assert observed == readings(None)


def test_the_board_server_streams_at_its_advance_instants() -> None:
    """Through the protocol: BoardServer(truth=...) offers the truth after each ADVANCE, so
    the stream's times are ADVANCE times (every 10th of a 20 kHz firmware's)."""
    board = VirtualBoard(seed=1)
    fw_end, board_end = InProcessLink.pair("board")
    with TruthStream() as stream:
        server = BoardServer(board, board_end, truth=stream)
        fw = Peer(fw_end, role=Role.FIRMWARE)
        board_end.set_handler(server.peer.handle)
        fw_end.set_handler(fw.handle)
        client = _connect(stream)
        try:
            fw.handshake(expected_role=Role.BOARD)
            fw.send("DRIVE_DC", volts=50.0, ramp_time=2e-3)
            for k in range(1, 61):
                (sample,) = fw.request("ADVANCE", time_ns=k * 50_000)
                assert sample.name == "BOARD_SAMPLE"
            got = _collect(client, 6)
            truth_now = board.sample().position_m
        finally:
            client.close()
            fw.close()
            server.close()
    assert [round(s.t_s * 1e6) for s in got] == [50 + 500 * i for i in range(6)]
    assert got[-1][1] > 20e-9  # 50 V x 0.947 nm/V on the way up
    assert abs(got[-1][1] - truth_now) < 5e-9  # the last sample is 0.5 ms old


def test_a_judge_that_stops_reading_never_stalls_the_board(observed: tuple[VirtualBoard, TruthStream,
                                                                          TruthClient]) -> None:
    """Frames beyond the queue are dropped whole: offers stay fast, and what is read
    afterwards is still a clean frame stream (no undecodable frames)."""
    board, stream, client = observed
    stream.period_s = 1e-6  # every offer sends
    t0 = time.monotonic()
    k = 0
    while stream.dropped_frames == 0 and k < 100_000:
        k += 1
        board.advance_to(k * 1e-6)
        stream.offer(board)
    assert stream.dropped_frames > 0, "the socket never filled"
    assert time.monotonic() - t0 < 5.0  # ~20k offers: the socket queue is kept small
    got = _drain(client)
    assert client.peer.link.stats.rx_invalid == 0
    assert len(got) >= 1000
    assert all(b[0] > a[0] for a, b in zip(got, got[1:], strict=False))


def test_a_new_observer_replaces_the_old(observed: tuple[VirtualBoard, TruthStream, TruthClient]) -> None:
    board, stream, first = observed
    second = _connect(stream)
    try:
        for k in range(1, 21):
            board.advance_to(k * TICK_S)
            stream.offer(board)
        assert len(_collect(second, 2)) >= 2
        with pytest.raises(TruthError):  # the old one's link was closed by the board
            for _ in range(50):
                first.poll(0.02)
    finally:
        second.close()


def test_judge_move_reports_a_silent_stream_and_a_refused_observer() -> None:
    with TruthStream() as stream:
        client = _connect(stream)
        try:
            with pytest.raises(TruthError, match="no ground truth"):
                judge_move(client, lambda: None, 1e-7, stall_s=0.1)
        finally:
            client.close()
        # nobody services the port: the handshake times out with a named error
        with pytest.raises(TruthError, match="no board identified itself"):
            TruthClient(stream.url, timeout_s=0.05, retries=1)


def _held_at(volts: float, seed: int) -> float:
    """Where a board of ``seed`` holds at ``volts`` after a 1 ms ramp (m): a DC target."""
    board = VirtualBoard(seed=seed)
    board.drive_dc(volts, 1e-3)
    board.advance_to(0.05)
    return board.sample().position_m


def test_judge_move_on_the_stream_uses_spec_windows(observed: tuple[VirtualBoard, TruthStream,
                                                                   TruthClient]) -> None:
    """A DC step judged on the stream with SPEC §6's window: reached (within +-2.48 nm for
    5 ms), settle time from the command's board time, final error on truth."""
    board, stream, client = observed
    stream.period_s = TICK_S
    t = [0.0]

    def run(ticks: int) -> None:
        for _ in range(ticks):
            t[0] += TICK_S
            board.advance_to(t[0])
            stream.offer(board)

    run(4)
    target = _held_at(60.0, seed=7)
    assert target == pytest.approx(60.0 * 0.947e-9, rel=0.01)  # the sub-step model's DC gain
    result = judge_move(client, lambda: board.drive_dc(60.0, 1e-3), target, on_poll=lambda: run(20), poll_s=0.0)
    assert result.reached and result.settle_time_ms is not None
    assert abs(result.final_error_nm) <= DEFAULT_WINDOW_M * 1e9 == pytest.approx(2.48)
    assert result.distance_nm == pytest.approx(target * 1e9, abs=0.1)  # judged from rest at 0
    assert 0.9 <= result.settle_time_ms <= 3.0  # a 1 ms ramp, then the 817 Hz mode settles
    assert result.overshoot_nm < 2.0  # a ramp of 10x the dominant time constant barely overshoots


#: the host clock of the wall-clock judge tests: board time + this (s), as two processes'
#: CLOCK_MONOTONIC readings differ by the board's start instant
_HOST_OFFSET_S = 1234.5


def _judged_dc_step(wall_clock: bool) -> tuple[float, float, float, float]:
    """A 60 V DC step commanded 0.85 ms after the newest truth sample (0.5 ms period, first
    at 50 us), judged by a client whose clock is board time + :data:`_HOST_OFFSET_S` + 50 us
    of latency: (settle ms, start_lead_s, board_time of the command's instant or nan, the
    newest sample's board time)."""
    board = VirtualBoard(seed=7)
    with TruthStream(period_s=0.5e-3) as stream:
        client = _connect(stream, wall_clock=wall_clock, clock=lambda: board.t_s + _HOST_OFFSET_S + 50e-6)
        try:
            t = 0.0
            for _ in range(20):  # 1 ms of samples, each drained at once: the least lag is seen
                t += TICK_S
                board.advance_to(t)
                stream.offer(board)
                client.poll()
            board.advance_to(t + 0.4e-3)  # no sample is due before 1.55 ms
            mapped = client.board_time(client.clock())
            assert client.latest is not None
            newest = client.latest.t_s
            target = _held_at(60.0, seed=7)

            def run(ticks: int = 20) -> None:
                nonlocal t
                for _ in range(ticks):
                    t = max(t, board.t_s) + TICK_S
                    board.advance_to(t)
                    stream.offer(board)

            result = judge_move(client, lambda: board.drive_dc(60.0, 1e-3), target, on_poll=run, poll_s=0.0)
            assert result.reached and result.settle_time_ms is not None
            return (result.settle_time_ms, client.start_lead_s, float("nan") if mapped is None else mapped,
                    newest)
        finally:
            client.close()


def test_a_wall_clock_judge_starts_at_the_command_mapped_onto_board_time() -> None:
    """SPEC §6 counts a settle from the setpoint change. On the wall clock the client maps
    the instant the command began onto board time by the smallest (arrival - board time) it
    saw, which is early by the least latency (here 50 us), never late; a lock-step client
    (no such mapping) starts at the newest sample, 0.85 ms before the command here. The same
    physics judged both ways differs by exactly that lead."""
    settle_wall, lead_wall, mapped, newest = _judged_dc_step(True)
    settle_lock, lead_lock, unmapped, newest_lock = _judged_dc_step(False)
    assert newest == newest_lock == pytest.approx(0.55e-3, abs=1e-9)  # 50 us, then every 0.5 ms
    assert mapped == pytest.approx(1.4e-3, abs=1e-9)  # the board's instant: offset and latency both cancel
    assert lead_wall == pytest.approx(0.85e-3, abs=1e-9)
    assert lead_lock == 0.0 and unmapped != unmapped  # nan: no mapping without wall_clock
    assert settle_lock - settle_wall == pytest.approx(0.85, abs=1e-6)  # ms
    assert 0.9 <= settle_wall <= 3.0  # the ramp of 1 ms, then the 817 Hz mode (as above)


def test_the_mapping_is_the_least_lag_and_never_late() -> None:
    """board_time(t) = t - min(arrival - board time): samples that arrive late (a busy
    judge) never move the mapping later, and a client without wall_clock maps nothing."""
    board = VirtualBoard(seed=3)
    host = [0.0]
    with TruthStream(period_s=0.5e-3) as stream:
        client = _connect(stream, wall_clock=True, clock=lambda: host[0])
        try:
            assert client.board_time(5.0) is None  # no sample yet
            for k, lag in enumerate((300e-6, 80e-6, 900e-6, 120e-6)):
                board.advance_to((k + 1) * 0.5e-3)
                stream.offer(board)
                host[0] = board.t_s + _HOST_OFFSET_S + lag
                assert len(client.poll()) == 1
            assert client.board_time(_HOST_OFFSET_S + 10.0) == pytest.approx(10.0 - 80e-6, abs=1e-9)
        finally:
            client.close()


class _ScriptedStream:
    """What judge_move uses of a TruthClient, for scripted streams: a wall-clock client whose
    command instant maps onto board time ``mapped_s``; ``poll`` is each test's own."""

    url = "fake"
    start_lead_s = 0.0
    mapped_s = 0.0

    def origin(self, frame: str) -> float:
        return 0.0

    def clock(self) -> float:
        return 0.0

    def board_time(self, t_s: float) -> float:
        return self.mapped_s


def test_samples_before_the_segment_s_start_are_not_judged() -> None:
    """A sample taken before the mapped start (in flight when the command began) is not
    part of the segment: a stage that was already in the window when it was taken does not
    give a settle time before the setpoint change."""

    class Stream(_ScriptedStream):
        mapped_s = 1.4e-3  # the command's instant on the board

        def __init__(self) -> None:
            self.latest: TruthSample | None = None
            self.batches = [[TruthSample(1.0e-3, 0.0)],
                            [TruthSample(1.2e-3, 50e-9)],  # in flight: taken before the command
                            [TruthSample(1.5e-3 + k * 0.5e-3, 50e-9) for k in range(20)]]

        def poll(self, timeout_s: float = 0.0) -> list[TruthSample]:
            out = self.batches.pop(0) if self.batches else []
            if out:
                self.latest = out[-1]
            return out

    stream = Stream()
    result = judge_move(stream, lambda: None, 50e-9, poll_s=0.0)  # type: ignore[arg-type]
    assert result.reached and result.settle_time_ms == pytest.approx(0.1, abs=1e-9)  # 1.5 - 1.4 ms
    assert stream.start_lead_s == pytest.approx(0.4e-3, abs=1e-12)


def test_a_stream_that_never_passes_the_segment_s_start_is_a_stall() -> None:
    """Samples that all precede the segment's start (a mapping gone wrong, a board whose
    stream lags) advance no segment, so they cannot keep a judge waiting for ever: after
    ``stall_s`` of them it raises TruthError, as for a silent stream."""

    class Stream(_ScriptedStream):  # every sample before the segment's start
        mapped_s = 10.0  # far after every sample below
        latest: TruthSample | None = TruthSample(1.0e-3, 0.0)
        polls = 0

        def poll(self, timeout_s: float = 0.0) -> list[TruthSample]:
            self.polls += 1
            assert self.polls < 5_000, "the judge kept waiting on samples before its segment's start"
            return [TruthSample(1.0e-3 + self.polls * 0.5e-3, 0.0)]

    stream = Stream()
    t = time.monotonic()
    with pytest.raises(TruthError, match="silent for 0.05 s"):
        judge_move(stream, lambda: None, 50e-9, poll_s=0.001, stall_s=0.05)  # type: ignore[arg-type]
    assert stream.polls > 1 and time.monotonic() - t < 5.0


def test_a_wall_clock_board_counts_the_firmware_s_silence_past_its_threshold() -> None:
    """A gap between two firmware commands longer than T = max(2 ms, 4 sample periods) is
    silent time, less T / 2 (virtual_board/observer.py): summed on the observer port, sent in BOARD_SILENCE
    before the next BOARD_TRUTH, read by the judge's client into each sample. A lock-step
    board (no clock: its time moves with ADVANCE) counts none."""
    from virtual_board.server import silence_threshold_s

    assert silence_threshold_s(2_000.0) == pytest.approx(2e-3) == silence_threshold_s(0.0)
    assert silence_threshold_s(200.0) == pytest.approx(20e-3)  # a 200 Hz firmware sends once a tick
    now = [0.0]
    for sample_hz, gaps_ms, silent_ms in (
        (2_000.0, (0.5, 1.0, 1.5, 2.0, 12.0, 0.5, 3.0), 11.0 + 2.0),  # each gap past 2 ms, less 1 ms
        (200.0, (5.0, 12.0, 19.5, 30.0), 20.0),  # T = 4 periods = 20 ms: 30 ms less 10 ms
    ):
        board = VirtualBoard(seed=1)
        fw_end, board_end = InProcessLink.pair("board")
        with TruthStream() as stream:
            server = BoardServer(board, board_end, clock=lambda: now[0], truth=stream, sample_hz=sample_hz)
            fw = Peer(fw_end, role=Role.FIRMWARE)
            board_end.set_handler(server.peer.handle)
            fw_end.set_handler(fw.handle)
            client = _connect(stream)
            try:
                now[0] = board.t_s + 1e-3
                fw.send("DRIVE_DC", volts=10.0, ramp_time=0.0)
                for gap in gaps_ms:
                    now[0] += gap * 1e-3
                    fw.send("DRIVE_DC", volts=10.0, ramp_time=0.0)
                assert stream.silent_s == pytest.approx(silent_ms * 1e-3, abs=1e-9), sample_hz
                stream.offer(board)
                (got,) = _collect(client, 1)
                assert got.silent_s == pytest.approx(silent_ms * 1e-3, abs=1e-6)  # (us on the wire)
                assert got.t_s == pytest.approx(board.t_s, abs=1e-6)
            finally:
                client.close()
                fw.close()
                server.close()
    board = VirtualBoard(seed=1)
    fw_end, board_end = InProcessLink.pair("board")
    with TruthStream() as stream:
        server = BoardServer(board, board_end, truth=stream)  # lock-step
        fw = Peer(fw_end, role=Role.FIRMWARE)
        board_end.set_handler(server.peer.handle)
        fw_end.set_handler(fw.handle)
        try:
            fw.handshake(expected_role=Role.BOARD)
            for k in (1, 2, 400):  # 20 ms between two ADVANCEs: an injected stall, not silence
                fw.request("ADVANCE", time_ns=k * 50_000)
            assert stream.silent_s == 0.0
        finally:
            fw.close()
            server.close()


@pytest.mark.parametrize("silent_ms", [0.0, 30.0])
def test_judge_move_extends_the_timeout_by_the_silent_time(observed: tuple[VirtualBoard, TruthStream,
                                                                          TruthClient], silent_ms: float) -> None:
    """A 57 nm DC step whose drive the board gets only 60 ms after the setpoint, past the
    SPEC timeout (2 d / v_max + 50 ms = 50.06 ms): not reached; with 30 ms of silence (the
    firmware without a CPU) inside the segment the timeout is 80 ms, and it is reached,
    settle time still counted from the setpoint change."""
    board, stream, client = observed
    stream.period_s = TICK_S
    t = [0.0]
    target = _held_at(60.0, seed=7)

    def run() -> None:
        for _ in range(20):
            t[0] += TICK_S
            if abs(t[0] - 10e-3 - TICK_S * 5) < TICK_S / 2:
                stream.silent_s += silent_ms * 1e-3
            if abs(t[0] - 60e-3 - TICK_S * 5) < TICK_S / 2:
                board.drive_dc(60.0, 1e-3)
            board.advance_to(t[0])
            stream.offer(board)

    for _ in range(5):
        t[0] += TICK_S
        board.advance_to(t[0])
        stream.offer(board)
    result = judge_move(client, lambda: None, target, on_poll=run, poll_s=0.0)
    if silent_ms == 0.0:
        assert not result.reached and result.settle_time_ms is None
    else:
        assert result.reached and result.settle_time_ms is not None
        assert 60.0 < result.settle_time_ms < 80.0
        assert client.latest is not None and client.latest.silent_s == pytest.approx(30e-3, abs=1e-6)


def test_the_silence_in_progress_reaches_the_judge_and_a_gone_firmware_counts_at_most_the_watchdog() -> None:
    """The gap in progress is reported as it grows (a judge's deadline may fall inside it),
    and a gap counts at most the board's watchdog timeout (300 ms): a firmware silent longer
    is gone, not starved, and no judge waits for it forever."""
    board = VirtualBoard(seed=1)
    now = [0.0]
    fw_end, board_end = InProcessLink.pair("board")
    with TruthStream() as stream:
        server = BoardServer(board, board_end, clock=lambda: now[0], truth=stream, sample_hz=2_000.0)
        fw = Peer(fw_end, role=Role.FIRMWARE)
        board_end.set_handler(server.peer.handle)
        fw_end.set_handler(fw.handle)
        client = _connect(stream)
        try:
            heard = now[0] = board.t_s + 1e-3
            fw.send("DRIVE_DC", volts=10.0, ramp_time=0.0)
            for gap_ms, silent_ms in ((1.5, 0.0), (12.0, 11.0), (40.0, 39.0)):  # no command since
                now[0] = heard + gap_ms * 1e-3
                server.housekeeping()  # integrates to now and offers the truth
                got = _collect(client, 1)[-1]
                assert got.silent_s == pytest.approx(silent_ms * 1e-3, abs=2e-6), gap_ms
            assert stream.silent_s == 0.0  # nothing has ended yet
            now[0] += 2.0  # 2 s more without a command: the watchdog's 300 ms at most
            fw.send("DRIVE_DC", volts=0.0, ramp_time=0.0)
            assert stream.silent_s == pytest.approx(0.300 - 1e-3, abs=1e-9)
        finally:
            client.close()
            fw.close()
            server.close()
