"""Where ``stickslip up`` advertises the running stack, so other commands find it.

A small JSON file: ``$STICKSLIP_STATE`` if set, else ``$XDG_RUNTIME_DIR/stickslip/up.json``,
else ``~/.cache/stickslip/up.json``. Written by ``up`` when the stack is ready, removed
when it stops. ``--port`` on the command line always wins. Besides the host URL it carries
``truth``, the board's simulation-only observer port (ground truth for a judge, SPEC §6).
"""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path
from typing import Any

from host.files import write_atomically

__all__ = ["state_path", "write_state", "read_state", "clear_state", "running_stack", "default_port", "truth_url"]


def state_path() -> Path:
    env = os.environ.get("STICKSLIP_STATE")
    if env:
        return Path(env)
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    base = Path(runtime) if runtime else Path.home() / ".cache"
    return base / "stickslip" / "up.json"


def write_state(data: dict[str, Any]) -> Path:
    """Advertise the stack: mode 0600 in a directory of mode 0700 (it names the ports that
    move the stage), written all or nothing and never through a symlink planted in its
    place (:func:`host.files.write_atomically`). Raises OSError."""
    path = state_path()
    path.parent.mkdir(mode=0o700, parents=True, exist_ok=True)
    if path.parent.stat().st_uid == os.getuid():
        os.chmod(path.parent, 0o700)
    write_atomically(path, json.dumps(data, sort_keys=True), mode=0o600)
    return path


def running_stack() -> dict[str, Any] | None:
    """The stack advertised at :func:`state_path` if its process is alive (a second ``up``
    refuses to start over it), else None; a stale file (its process gone) is removed."""
    data = read_state()
    if data is None:
        with contextlib.suppress(OSError):
            if state_path().is_file():
                state_path().unlink()  # stale: its process is gone
        return None
    return data


def read_state() -> dict[str, Any] | None:
    """The advertised stack, or None (missing, unreadable, or its process is gone)."""
    try:
        data = json.loads(state_path().read_text())
    except (OSError, ValueError):
        return None
    pid = data.get("pid")
    if isinstance(pid, int):
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return None
        except PermissionError:
            pass
    return data if isinstance(data, dict) else None


def clear_state(pid: int | None = None) -> None:
    """Remove the state file (only if it is ``pid``'s, when given)."""
    data = read_state()
    if pid is not None and data is not None and data.get("pid") != pid:
        return
    with contextlib.suppress(OSError):
        state_path().unlink()


def default_port() -> str | None:
    """``$STICKSLIP_PORT``, else the host URL of a running ``stickslip up``."""
    env = os.environ.get("STICKSLIP_PORT")
    if env:
        return env
    data = read_state()
    url = data.get("host") if data else None
    return url if isinstance(url, str) else None


def truth_url(data: dict[str, Any] | None = None) -> str | None:
    """The board's observer port (``socket://127.0.0.1:PORT``) of the advertised stack
    (``data``, else the state file), or None if there is none."""
    data = read_state() if data is None else data
    url = data.get("truth") if data else None
    return url if isinstance(url, str) and url else None
