"""The optional compiled build of the lock-step hot path, and the finder that loads it.

``stickslip native build`` (``host.native``) compiles the modules in
:data:`COMPILED_MODULES` with mypyc, from these same sources, into a cache directory named
after a digest of every ``.py`` file of the four packages. At import, :func:`activate`
(run by ``protocol/__init__``, which every package imports first) looks for a build whose
digest matches the sources as they are now; if there is one, a meta-path finder loads
those modules from it. Otherwise nothing happens and every module is the plain Python
source: the pure-Python path is the fallback, always complete, never a second copy.

Why it exists: the lock-step tick through the protocol costs ~38 us of CPU in CPython 3.11
on the project's machine (a real-time factor of 1.3 at 20 kHz) after three rounds of
flattening; compiled, the same code runs it in ~16 us (BENCHMARKS.md, "Lock-step closed
loop"). The results are the same bit for bit (tests/test_native.py).

Why keyed by a digest of all sources: a compiled module from older sources would silently
run old code after an edit. Any edit in any of the four packages changes the digest, so a
stale build is never loaded (``status()`` says so); rebuilding takes about a minute.

Environment:

- ``STICKSLIP_NATIVE=0`` -- never load a build (the pure-Python path; tests compare the two).
- ``STICKSLIP_NATIVE_DIR`` -- the cache directory (default
  ``$XDG_CACHE_HOME/stickslip/native``, else ``~/.cache/stickslip/native``).
"""

from __future__ import annotations

import hashlib
import importlib.abc
import importlib.machinery
import importlib.util
import json
import os
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from types import ModuleType

__all__ = ["COMPILED_MODULES", "NativeStatus", "activate", "build_dir", "cache_root", "source_digest", "status"]

#: the modules a build compiles: the lock-step tick's path through the board's physics,
#: the board server, the firmware's tick and loops, the executive and the host's probe.
#: Left out: the generated codecs (built by ``exec`` at import), the links and the Peer
#: (they subclass or call into classes that stay Python), and everything off the tick.
COMPILED_MODULES: tuple[str, ...] = (
    "virtual_board.plant",
    "virtual_board.amplifier",
    "virtual_board.contact",
    "virtual_board.interferometer",
    "virtual_board.board",
    "virtual_board.server",
    "firmware_py.firmware",
    "firmware_py.executive",
    "firmware_py.board_link",
    "firmware_py.monitors",
    "firmware_py.coarse",
    "firmware_py.fine",
    "host.sim.lockstep",
    "host.sim.metrics",
)

#: the packages whose sources the digest covers
PACKAGES: tuple[str, ...] = ("protocol", "firmware_py", "virtual_board", "host")

MANIFEST = "manifest.json"
_NO_BUILD = "no build for these sources (stickslip native build)"


@dataclass(frozen=True)
class NativeStatus:
    """Whether this process runs the compiled build, and why (not)."""

    active: bool
    #: one line: "loaded", "disabled by STICKSLIP_NATIVE=0", "no build for these sources", ...
    reason: str
    #: the build directory for the present sources (it may not exist)
    directory: str
    digest: str
    #: the modules loaded compiled (empty when not active)
    modules: tuple[str, ...] = ()


_status: NativeStatus | None = None


def source_root() -> Path:
    """The directory that holds the four packages (the checkout, or site-packages)."""
    return Path(__file__).resolve().parent.parent


def source_files(root: Path | None = None) -> list[Path]:
    """Every ``.py`` file of :data:`PACKAGES` under ``root``, sorted by relative path (the
    digest's input)."""
    root = source_root() if root is None else root
    rels: list[str] = []
    for pkg in PACKAGES:
        # os.walk and strings, not Path.rglob: this runs at every process start (~3 ms)
        for d, dirs, names in os.walk(root / pkg):
            dirs[:] = [x for x in dirs if x != "__pycache__"]
            rel = os.path.relpath(d, root).replace(os.sep, "/")
            rels.extend(f"{rel}/{n}" for n in names if n.endswith(".py"))
    return [root / r for r in sorted(rels)]


def source_digest(root: Path | None = None) -> str:
    """SHA-256 (hex) over the relative path and bytes of every file of :func:`source_files`."""
    root = source_root() if root is None else root
    h = hashlib.sha256()
    base = len(str(root)) + 1
    for p in source_files(root):
        h.update(str(p)[base:].replace(os.sep, "/").encode())
        h.update(b"\0")
        with open(p, "rb") as f:
            h.update(f.read())
        h.update(b"\0")
    return h.hexdigest()


def cache_root() -> Path:
    """Where builds are kept (``STICKSLIP_NATIVE_DIR``, else the user's cache directory)."""
    env = os.environ.get("STICKSLIP_NATIVE_DIR")
    if env:
        return Path(env)
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = Path(xdg) if xdg else Path.home() / ".cache"
    return base / "stickslip" / "native"


def build_tag() -> str:
    """The interpreter ABI a build is for: its extension suffix without the dots
    (``cpython-311-x86_64-linux-gnu``)."""
    suffix = importlib.machinery.EXTENSION_SUFFIXES[0]  # ".cpython-311-x86_64-linux-gnu.so"
    return suffix.strip(".").rsplit(".", 1)[0] if suffix.count(".") >= 2 else f"{sys.implementation.cache_tag}-{suffix}"


def build_dir(digest: str, root: Path | None = None) -> Path:
    """The directory of the build for sources of ``digest`` on this interpreter."""
    return (cache_root() if root is None else root) / f"{build_tag()}-{digest[:20]}"


class _Finder(importlib.abc.MetaPathFinder):
    """Loads the listed modules from their compiled files; every other name is not ours."""

    def __init__(self, files: dict[str, str]) -> None:
        self.files = files

    def find_spec(self, fullname: str, path: Sequence[str] | None = None,
                  target: ModuleType | None = None) -> importlib.machinery.ModuleSpec | None:
        del path, target
        file = self.files.get(fullname)
        if file is None:
            return None
        loader = importlib.machinery.ExtensionFileLoader(fullname, file)
        return importlib.util.spec_from_file_location(fullname, file, loader=loader)


def _load_manifest(directory: Path, digest: str) -> tuple[dict[str, str] | None, str]:
    try:
        manifest = json.loads((directory / MANIFEST).read_text())
    except FileNotFoundError:
        return None, _NO_BUILD
    except (OSError, ValueError) as exc:
        return None, f"unreadable manifest in {directory}: {exc}"
    if manifest.get("digest") != digest or manifest.get("tag") != build_tag():
        return None, f"the build in {directory} is for other sources"
    files: dict[str, str] = {}
    for name, rel in dict(manifest.get("files", {})).items():
        f = directory / rel
        if not f.is_file():
            return None, f"the build in {directory} lacks {rel}"
        files[str(name)] = str(f)
    return files, "loaded"


def activate() -> NativeStatus:
    """Install the finder for a build of the present sources, once per process (the first
    call decides; later calls return the same status). Must run before any compiled
    module is imported: ``protocol/__init__`` calls it."""
    global _status
    if _status is not None:
        return _status
    if os.environ.get("STICKSLIP_NATIVE", "1").strip() == "0":
        _status = NativeStatus(False, "disabled by STICKSLIP_NATIVE=0", "", "")
        return _status
    root = cache_root()
    if not root.is_dir():  # no build was ever made: do not even hash the sources
        _status = NativeStatus(False, _NO_BUILD, "", "")
        return _status
    digest = source_digest()
    directory = build_dir(digest, root)
    files, reason = _load_manifest(directory, digest)
    already = sorted(m for m in COMPILED_MODULES if m in sys.modules)
    if files is not None and already:  # imported as Python before us: mixing is not safe
        files, reason = None, f"not loaded: {', '.join(already)} imported before protocol"
    if files is None:
        _status = NativeStatus(False, reason, str(directory), digest)
        return _status
    sys.meta_path.insert(0, _Finder(files))
    modules = tuple(m for m in COMPILED_MODULES if m in files)
    _status = NativeStatus(True, reason, str(directory), digest, modules)
    return _status


def status() -> NativeStatus:
    """This process's :class:`NativeStatus` (activating first if nothing has yet)."""
    return activate()
