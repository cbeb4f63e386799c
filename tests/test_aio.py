"""host.aio: the asyncio client, on two lock-step axes on a python-can ``virtual`` bus
(firmware and board threads in this process; motion judged on the boards' true positions)."""

from __future__ import annotations

import asyncio
import contextlib
import itertools
import os
import time
from collections.abc import Iterator

import pytest

from host.aio import AsyncPositioner
from host.client import CommandRefused, InvalidArgument, MoveTimeout, PositionerError
from host.stack.can_stack import CanStack, can_url
from protocol.enums import ErrorCode

NM = 1e-9
_channels = itertools.count()


def _true_position(stack: CanStack, axis: int) -> float:
    """The board's body position (slider + sub-step), as a logic analyser sees it (m)."""
    b = stack.board(axis)
    return b.contact.w + b.plant.x_sub()


@pytest.fixture(scope="module")
def stack() -> Iterator[CanStack]:
    ch = f"virtual:stickslip-aio-{os.getpid()}-{next(_channels)}"
    with CanStack(ch, axes=2, lockstep=True, seed=11) as s:
        yield s
        assert s.errors() == []


def _url(stack: CanStack, axis: int) -> str:
    return can_url(stack.interface_channel, stack.nodes[axis].firmware)


def test_two_axes_move_at_once_and_the_loop_stays_free(stack: CanStack) -> None:
    async def main() -> tuple[list[float], int, list[bool]]:
        ticks = 0

        async def ticker() -> None:  # the event loop must keep running while both wait
            nonlocal ticks
            while True:
                await asyncio.sleep(0.005)
                ticks += 1

        async with AsyncPositioner(_url(stack, 0)) as x, AsyncPositioner(_url(stack, 1)) as y:
            tick_task = asyncio.create_task(ticker())
            mx, my = await asyncio.gather(x.move_to("300nm"), y.move_to("-25um"))
            waits = asyncio.gather(mx.wait(30), my.wait(30))
            seen: list[bool] = []  # status reads of y while its move is being waited on
            while not waits.done():
                seen.append((await y.status()).moving)
                await asyncio.sleep(0.01)
            sx, sy = await waits
            tick_task.cancel()
            return [sx.position_m, sy.position_m], ticks, seen

    (px, py), ticks, seen = asyncio.run(main())
    assert abs(px - 300 * NM) <= 5 * NM and abs(py + 25e-6) <= 5 * NM  # the firmware's words
    assert abs(_true_position(stack, 0) - 300 * NM) <= 10 * NM  # and the boards' truth
    assert abs(_true_position(stack, 1) + 25e-6) <= 10 * NM
    assert seen.count(True) >= 3  # status got through while wait() held the same link
    assert ticks >= 3


def test_a_wait_timeout_stops_the_axis_and_a_cancel_leaves_it_moving(stack: CanStack) -> None:
    async def main() -> tuple[bool, bool, float, bool]:
        async with AsyncPositioner(_url(stack, 0)) as x:
            mv = await x.move_by("1mm")  # >= 0.57 s of firmware time: no lock-step run is done in 50 ms
            with pytest.raises(MoveTimeout, match="stopped"):
                await mv.wait(0.05)
            stopped = not (await x.status()).moving

            mv = await x.move_by("-1mm")
            task = asyncio.create_task(mv.wait(30, poll_s=0.01))
            await asyncio.sleep(0.05)
            t0 = time.monotonic()
            task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await task
            cancel_s = time.monotonic() - t0
            still = (await x.status()).moving  # cancelling a wait is not a STOP
            await x.stop()
            after_stop = (await x.status()).moving
            return stopped, still, cancel_s, after_stop

    stopped, still, cancel_s, after_stop = asyncio.run(main())
    assert stopped and still and not after_stop
    assert cancel_s < 2.0  # one 10 ms poll, plus a busy machine's scheduling


def test_refusals_bad_input_and_misuse_keep_the_exception_tree(stack: CanStack) -> None:
    async def main() -> None:
        p = AsyncPositioner(_url(stack, 1))
        with pytest.raises(PositionerError, match="not open"):
            await p.status()
        async with p:
            with pytest.raises(CommandRefused) as refused:
                await p.move_to("150mm")
            assert refused.value.code is ErrorCode.SOFT_LIMIT
            with pytest.raises(InvalidArgument):
                await p.move_to("3 parsec")
            with pytest.raises(InvalidArgument):
                await p.set_param("fine.no_such_gain", 1.0)
            assert await p.set_param("telemetry.rate_hz", "200Hz") == pytest.approx(200.0)
            v = await p.set_velocity("200um/s")
            assert v == pytest.approx(200e-6, rel=0.01) and await p.velocity() == pytest.approx(v)
    asyncio.run(main())
    with pytest.raises(TypeError, match="URL"):
        AsyncPositioner(link=object())


def test_telemetry_streams_and_restores_the_rate(stack: CanStack) -> None:
    async def main() -> tuple[list[int], float, float]:
        async with AsyncPositioner(_url(stack, 0)) as x:
            before = await x.get_param("telemetry.rate_hz")
            times: list[int] = []
            # until 30 samples (lock-step time runs slower than the wall's here), closed at once
            async with contextlib.aclosing(x.telemetry(1000.0)) as stream:
                async for sample in stream:
                    times.append(sample.time_us)
                    if len(times) >= 30:
                        break
            return times, before, await x.get_param("telemetry.rate_hz")

    times, before, after = asyncio.run(main())
    assert after == before and len(times) == 30
    steps = sorted(b - a for a, b in itertools.pairwise(times))
    assert steps[len(steps) // 2] == pytest.approx(1000, abs=60)  # 1 kHz in the firmware's time (us)



def test_reference_then_a_move_lands_relative_to_the_mark() -> None:
    """On a stack of its own (the module's axes stay in the power-up frame): seed 11's stage
    powered up 52 um past its mark, so the backward search is short."""
    ch = f"virtual:stickslip-aio-ref-{os.getpid()}"
    with CanStack(ch, axes=1, lockstep=True, seed=11) as stack:
        mark = stack.board(0).frame_origins()["mark"]
        assert mark == pytest.approx(-52.09e-6, abs=0.01e-6)

        async def main() -> tuple[bool, bool, float, float]:
            async with AsyncPositioner(_url(stack, 0)) as x:
                before = await x.referenced()
                search = await x.reference("backward")
                zeroed = (await search.wait(60)).position_m
                after = await x.referenced()
                final = await (await x.move_to("30um")).wait(60)
                return before, after, zeroed, final.position_m

        before, after, zeroed, pos = asyncio.run(main())
        assert not before and after
        assert abs(pos - 30e-6) <= 5 * NM
        assert abs(zeroed) < 1e-6  # the search holds where it stopped, just past the mark
        assert abs(stack.board(0).true_position("mark") - 30e-6) <= 10 * NM  # on truth: 30 um past the mark
        assert stack.errors() == []
