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

__all__ = ["state_path", "write_state", "read_state", "clear_state", "default_port", "truth_url"]


def state_path() -> Path:
    env = os.environ.get("STICKSLIP_STATE")
    if env:
        return Path(env)
    runtime = os.environ.get("XDG_RUNTIME_DIR")
    base = Path(runtime) if runtime else Path.home() / ".cache"
    return base / "stickslip" / "up.json"


def write_state(data: dict[str, Any]) -> Path:
    path = state_path()
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, sort_keys=True))
    tmp.replace(path)
    return path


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
