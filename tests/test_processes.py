"""The stack as OS processes: ``stickslip up`` lifecycle, cross-process lock-step, and the
main job ``stickslip demo``. Wall-clock tests: few, bounded, tolerant."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from host.client import Positioner
from host.stack.processes import Stack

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


def test_up_advertises_the_stack_and_cleans_up_on_sigterm(tmp_path: Path) -> None:
    state = tmp_path / "up.json"
    env = dict(os.environ, STICKSLIP_STATE=str(state), PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "host.cli", "up", "--host-port", "0"], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline()
        assert line.startswith("stickslip up: host socket://127.0.0.1:"), line
        data = json.loads(state.read_text())
        assert data["pid"] == proc.pid and len(data["pids"]) == 2 and data["tick_hz"] == "2000"
        with Positioner(data["host"]) as axis:
            status = axis.move_to("150nm").wait(timeout=10)
            assert abs(status.position_m - 150e-9) <= 5e-9
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(timeout=20) == 0
        deadline = time.monotonic() + 5
        while not all(_gone(p) for p in data["pids"]) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert all(_gone(p) for p in data["pids"])
        assert not state.exists()
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        for f in (proc.stdout, proc.stderr):
            if f is not None:
                f.close()


def test_cross_process_lockstep_stack_moves() -> None:
    with Stack(lockstep=True) as stack, Positioner(stack.host_url) as axis:
        assert stack.info()["tick_hz"] == "20000" and stack.info()["lockstep"] == "1"
        fine = axis.move_to("100nm").wait(timeout=20)
        assert abs(fine.position_m - 100e-9) <= 5e-9
        coarse = axis.move_to("200um").wait(timeout=30)
        assert abs(coarse.position_m - 200e-6) <= 5e-9
        assert coarse.slip_events > 1000  # about 200 um / 180 nm sawtooth steps
    assert all(_gone(p) for p in stack.pids) if stack.pids else True


def test_demo_json_reaches_every_target_within_60_s() -> None:
    t0 = time.monotonic()
    proc = subprocess.run([sys.executable, "-m", "host.cli", "demo", "--json"], capture_output=True, text=True,
                          timeout=120)
    wall = time.monotonic() - t0
    assert proc.returncode == 0, proc.stderr[-2000:]
    report = json.loads(proc.stdout)
    assert report["all_reached"] is True
    targets = [r["target_nm"] for r in report["targets"]]
    assert targets == pytest.approx([100.0, 1e6, -5e5, 0.0])
    for r in report["targets"]:
        assert r["reached"] and abs(r["final_error_nm"]) <= 2.5
    assert report["targets"][0]["slip_events"] == 0  # the fine step never slips
    assert report["targets"][1]["slip_events"] > 5000  # 1 mm of ~180 nm steps
    assert report["stack"]["tick_hz"] == "2000"
    assert wall < 60.0
