"""Build, inspect and remove the compiled (mypyc) build that ``protocol.native`` loads.

A build compiles :data:`protocol.native.COMPILED_MODULES` from a staged copy of the four
packages' sources, so what is compiled is exactly what the digest names, even if a file
is edited while the compiler runs. It needs mypy (which carries mypyc; the ``test`` and
``native`` extras install it) and a C compiler. It takes about a minute on 2 cores and is
done once per version of the sources: ``build()`` returns at once when the build exists.

The result lives in ``protocol.native.build_dir(digest)``; it is written into a temporary
sibling directory and renamed into place with its manifest, so a process never sees a
half-written build.
"""

from __future__ import annotations

import importlib.machinery
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

from protocol import native

__all__ = ["BuildError", "BuildResult", "build", "clean"]

# mypyc's C is compiled with -Werror; its NaN tests (x != x) trip GCC's self-comparison
# warning, which says nothing about our code
_CFLAGS = "-Wno-tautological-compare"


class BuildError(RuntimeError):
    """The compiler is missing or failed; the message names the cause in one line."""


@dataclass(frozen=True)
class BuildResult:
    directory: str
    digest: str
    modules: tuple[str, ...]
    #: False when a build for these sources was already there (nothing compiled)
    built: bool
    seconds: float


def _stage(dest: Path) -> str:
    """Copy the four packages' ``.py`` files (and ``py.typed``) to ``dest``; returns the
    digest of the copy."""
    root = native.source_root()
    for f in native.source_files(root):
        rel = f.relative_to(root)
        (dest / rel).parent.mkdir(parents=True, exist_ok=True)
        shutil.copyfile(f, dest / rel)
    for pkg in native.PACKAGES:
        typed = root / pkg / "py.typed"
        if typed.is_file():
            shutil.copyfile(typed, dest / pkg / "py.typed")
    return native.source_digest(dest)


_SETUP = """\
from mypyc.build import mypycify
from setuptools import setup

paths = {paths!r}
setup(name="stickslip-native", ext_modules=mypycify(
          ["--ignore-missing-imports", "--python-version", "3.11", *paths], opt_level="3"),
      script_args=["build_ext", "--inplace", "-j", "{jobs}"])
"""


def build(*, force: bool = False, jobs: int | None = None, verbose: bool = False) -> BuildResult:
    """Compile the hot-path modules for the present sources (nothing to do if that build
    exists, unless ``force``). Raises :class:`BuildError` with a one-line reason."""
    try:
        return _build(force=force, jobs=jobs, verbose=verbose)
    except OSError as exc:  # an unwritable cache, a full disk: one line, not a traceback
        raise BuildError(f"{exc.strerror or exc} ({exc.filename or native.cache_root()})") from exc


def _build(*, force: bool, jobs: int | None, verbose: bool) -> BuildResult:
    try:
        import mypyc  # noqa: F401
    except ImportError as exc:
        raise BuildError("mypyc is not installed: pip install 'stickslip[native]' (mypy carries it)") from exc
    if shutil.which(os.environ.get("CC", "cc")) is None and shutil.which("gcc") is None:
        raise BuildError("no C compiler (cc or gcc) on PATH")
    digest = native.source_digest()
    target = native.build_dir(digest)
    if not force and (target / native.MANIFEST).is_file():
        present = json.loads((target / native.MANIFEST).read_text()).get("files", {})
        return BuildResult(str(target), digest, tuple(present), False, 0.0)
    start = time.monotonic()
    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(prefix="stickslip-native-") as tmp:
        src = Path(tmp) / "src"
        staged = _stage(src)
        if staged != digest:
            raise BuildError("the sources changed while they were copied: run the build again")
        paths = [m.replace(".", "/") + ".py" for m in native.COMPILED_MODULES]
        (src / "setup_native.py").write_text(_SETUP.format(paths=paths, jobs=jobs or os.cpu_count() or 1))
        env = dict(os.environ, CFLAGS=(os.environ.get("CFLAGS", "") + " " + _CFLAGS).strip(),
                   MYPY_CACHE_DIR=str(Path(tmp) / "mypy-cache"), PYTHONDONTWRITEBYTECODE="1",
                   STICKSLIP_NATIVE="0")
        proc = subprocess.run([sys.executable, "setup_native.py"], cwd=src, env=env, capture_output=True,
                              text=True, stdin=subprocess.DEVNULL)
        if proc.returncode != 0:
            out = (proc.stdout + proc.stderr).strip().splitlines()
            errors = [ln for ln in out if " error" in ln or "Error" in ln] or out[-1:]
            if verbose:
                sys.stderr.write(proc.stdout + proc.stderr)
            raise BuildError(f"mypyc failed ({proc.returncode}): {errors[0] if errors else 'no output'}")
        if verbose:
            sys.stderr.write(proc.stdout + proc.stderr)
        suffix = importlib.machinery.EXTENSION_SUFFIXES[0]
        files: dict[str, str] = {}
        for module in native.COMPILED_MODULES:
            rel = module.replace(".", "/") + suffix
            if not (src / rel).is_file():
                raise BuildError(f"mypyc produced no {rel}")
            files[module] = rel
        # the group's shared library (one per build, named after the module list)
        for lib in src.glob(f"*__mypyc{suffix}"):
            files[lib.name[: -len(suffix)]] = lib.name
        staging = Path(tempfile.mkdtemp(prefix=target.name + ".", dir=target.parent))
        for rel in files.values():
            (staging / rel).parent.mkdir(parents=True, exist_ok=True)
            shutil.copyfile(src / rel, staging / rel)
        manifest = {"digest": digest, "tag": native.build_tag(), "files": files,
                    "python": sys.version.split()[0], "built_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
        (staging / native.MANIFEST).write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
        if target.exists():
            shutil.rmtree(target)
        staging.rename(target)
    return BuildResult(str(target), digest, native.COMPILED_MODULES, True, time.monotonic() - start)


def clean(*, keep_current: bool = False) -> list[str]:
    """Remove the builds in the cache (all, or all but the present sources'); returns the
    directories removed."""
    root = native.cache_root()
    if not root.is_dir():
        return []
    keep = native.build_dir(native.source_digest()).name if keep_current else None
    removed = []
    for d in sorted(root.iterdir()):
        if d.is_dir() and d.name != keep:
            shutil.rmtree(d)
            removed.append(str(d))
    return removed
