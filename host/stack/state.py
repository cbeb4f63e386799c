"""Where ``stickslip up`` advertises the running stack, so other commands find it.

A small JSON file: ``$STICKSLIP_STATE`` if set, else ``$XDG_RUNTIME_DIR/stickslip/up.json``,
else ``~/.cache/stickslip/up.json``. Written by ``up`` when the stack is ready, removed
when it stops. ``--port`` on the command line always wins. Besides the host URL it carries
``token``, the stack's random 48-bit access token (12 hex digits; the firmware refuses a
session without it, so only who can read this 0600 file may connect), and ``truth``, the
board's simulation-only observer port (ground truth for a judge, SPEC §6).
"""

from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path
from typing import Any

from host.files import write_atomically

__all__ = [
    "state_path", "write_state", "read_state", "clear_state", "running_stack", "default_port", "truth_url",
    "new_token", "parse_token", "format_token", "default_token", "TOKEN_ENV",
]

#: the environment variable that carries a stack's token (12 hex digits)
TOKEN_ENV = "STICKSLIP_TOKEN"
_TOKEN_HEX = 12  # 48 bits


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


def new_token() -> int:
    """A fresh random 48-bit stack token (``secrets``)."""
    import secrets

    return secrets.randbits(4 * _TOKEN_HEX)


def format_token(token: int) -> str:
    """The token as 12 lower-case hex digits."""
    return f"{token:0{_TOKEN_HEX}x}"


def parse_token(text: str, name: str = "token") -> int:
    """A token from its 12 hex digits; ``ValueError`` with a one-line message otherwise."""
    t = text.strip().lower()
    if len(t) != _TOKEN_HEX or any(c not in "0123456789abcdef" for c in t):
        raise ValueError(f"{name}: expected {_TOKEN_HEX} hex digits (the `token` of the state file `up` writes)")
    return int(t, 16)


def default_token(url: str | None) -> int | None:
    """``$STICKSLIP_TOKEN``, else the token of the running ``stickslip up`` when ``url`` is
    the host URL it advertises, else None. Raises ``ValueError`` for a malformed
    ``$STICKSLIP_TOKEN``."""
    env = os.environ.get(TOKEN_ENV)
    if env:
        return parse_token(env, f"${TOKEN_ENV}")
    data = read_state()
    if not data or (url is not None and data.get("host") != url):
        return None
    token = data.get("token")
    try:
        return parse_token(token) if isinstance(token, str) else None
    except ValueError:
        return None
