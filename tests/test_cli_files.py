"""Files the CLI writes (issue 10, item 6): all or nothing. ``record`` once opened its
output with ``open("w")``, so a kill at write time destroyed an earlier recording."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from host.files import write_atomically


def test_write_atomically_replaces_whole_or_not_at_all(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    out = tmp_path / "run.csv"
    out.write_text("the earlier recording\n")
    write_atomically(out, "new\n" * 1000)
    assert out.read_text() == "new\n" * 1000
    assert [p.name for p in tmp_path.iterdir()] == ["run.csv"]  # no temporary left

    def fail(fd: int) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr(os, "fsync", fail)  # the disk fails (or we are killed) mid-write
    with pytest.raises(OSError, match="No space left"):
        write_atomically(out, "half")
    assert out.read_text() == "new\n" * 1000  # the earlier file is whole
    assert [p.name for p in tmp_path.iterdir()] == ["run.csv"]


def test_write_atomically_does_not_follow_a_planted_link(tmp_path: Path) -> None:
    victim = tmp_path / "victim"
    victim.write_text("keep me\n")
    out = tmp_path / "run.csv"
    (tmp_path / f".{out.name}.{os.getpid()}.tmp").symlink_to(victim)  # someone planted the temp name
    with pytest.raises(OSError):
        write_atomically(out, "data")
    assert victim.read_text() == "keep me\n" and not out.exists()


def test_the_state_file_is_private_atomic_and_a_stale_one_is_noticed(tmp_path: Path,
                                                                     monkeypatch: pytest.MonkeyPatch) -> None:
    import json
    import stat

    from host.stack import state

    path = tmp_path / "run" / "stickslip" / "up.json"
    monkeypatch.setenv("STICKSLIP_STATE", str(path))
    victim = tmp_path / "victim"
    victim.write_text("keep me\n")
    path.parent.mkdir(parents=True)
    path.symlink_to(victim)  # planted where the state file goes
    state.write_state({"pid": os.getpid(), "host": "socket://127.0.0.1:1"})
    assert victim.read_text() == "keep me\n"  # replaced the link, did not write through it
    assert not path.is_symlink() and stat.S_IMODE(path.stat().st_mode) == 0o600
    assert stat.S_IMODE(path.parent.stat().st_mode) == 0o700
    assert state.running_stack() == {"pid": os.getpid(), "host": "socket://127.0.0.1:1"}
    path.write_text(json.dumps({"pid": 2**22 + 12345, "host": "socket://127.0.0.1:2"}))  # a dead pid
    assert state.running_stack() is None and not path.exists()  # stale: noticed and removed


def test_up_refuses_a_bad_config_before_starting_anything(tmp_path: Path) -> None:
    """It once started the board, waited 30 s for it and exited 3 ("board did not start")."""
    import subprocess
    import sys
    import time

    bad = tmp_path / "bin.toml"
    bad.write_bytes(b"\xff\xfe\x00")
    env = dict(os.environ, STICKSLIP_STATE=str(tmp_path / "up.json"))
    t0 = time.monotonic()
    run = subprocess.run([sys.executable, "-m", "host.cli", "up", "--config", str(bad)], capture_output=True,
                         text=True, timeout=60, env=env)
    assert run.returncode == 2 and "not a TOML text file" in run.stderr, run.stderr
    assert len(run.stderr.strip().splitlines()) == 1 and time.monotonic() - t0 < 10.0
