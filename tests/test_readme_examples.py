"""The README's examples are tests: each ``<!-- example: NAME -->`` code block runs here as
written, against what it names (a running stack, pytest with the plugin)."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent


def _example(name: str) -> str:
    text = (REPO / "README.md").read_text()
    m = re.search(rf"<!-- example: {re.escape(name)} -->\n```python\n(.*?)```", text, re.S)
    assert m is not None, f"README example {name!r} not found"
    return m.group(1)


def test_the_pytest_fixture_example_runs_under_pytest_with_the_plugin(tmp_path: Path) -> None:
    (tmp_path / "test_example.py").write_text(_example("pytest"))
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "no:xdist",
                        str(tmp_path / "test_example.py")], capture_output=True, text=True, cwd=tmp_path, timeout=120)
    assert r.returncode == 0 and "1 passed" in r.stdout, r.stdout + r.stderr


def test_the_reference_example_runs_under_pytest_with_the_plugin(tmp_path: Path) -> None:
    (tmp_path / "test_reference_example.py").write_text(_example("reference"))
    r = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "-p", "no:xdist",
                        str(tmp_path / "test_reference_example.py")], capture_output=True, text=True, cwd=tmp_path,
                       timeout=120)
    assert r.returncode == 0 and "1 passed" in r.stdout, r.stdout + r.stderr


@pytest.mark.wallclock
def test_the_client_example_runs_against_a_running_stack(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """As a user runs it: `stickslip up` advertises the stack, `Positioner()` finds it."""
    import os

    from host.stack.processes import Stack
    from host.stack.state import write_state

    script = tmp_path / "example.py"
    script.write_text(_example("client") + "\nwith Positioner() as again:\n    print('FINAL', again.status().target_m)\n")
    state = tmp_path / "state" / "up.json"
    monkeypatch.setenv("STICKSLIP_STATE", str(state))
    monkeypatch.delenv("STICKSLIP_PORT", raising=False)
    monkeypatch.delenv("STICKSLIP_TOKEN", raising=False)
    with Stack() as stack:
        write_state(stack.info() | {"pid": os.getpid()})  # what `stickslip up` advertises
        r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120, cwd=REPO)
        assert r.returncode == 0, r.stderr
        final = float(r.stdout.split("FINAL")[1])
        assert abs(final - 1.0001e-3) < 1e-12  # the target it moved to (judged on truth in the e2e tests)
        assert json.loads(state.read_text())["token"] == f"{stack.token:012x}"


def test_the_controller_example_moves_two_can_axes(tmp_path: Path) -> None:
    script = tmp_path / "xy.py"
    script.write_text(_example("controller").replace('"virtual:xy"', f'"virtual:xy-{__import__("os").getpid()}"'))
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert r.returncode == 0, r.stderr
    x, y = json.loads(r.stdout.strip().splitlines()[-1])
    assert abs(x - 20_000) <= 5 and abs(y + 5_000) <= 5


def test_the_monitor_example_prints_the_traffic_of_a_move(tmp_path: Path) -> None:
    script = tmp_path / "tap.py"
    script.write_text(_example("monitor"))
    r = subprocess.run([sys.executable, str(script)], capture_output=True, text=True, timeout=120, cwd=REPO)
    assert r.returncode == 0, r.stderr
    lines = r.stdout.splitlines()
    assert lines[0].split()[:3] == ["time/s", "link", "direction"]
    assert any("MOVE_ABS" in line and "position=2e-07 m" in line for line in lines), lines[:20]
    assert any("SESSION" in line for line in lines) and any(" ACK" in line for line in lines)
