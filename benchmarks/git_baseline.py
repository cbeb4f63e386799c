"""A module of this repository as it was at a git commit, loaded beside today's: the
baseline of an A/B benchmark (``plan_profile.py``, ``step_sim_ab.py``)."""

from __future__ import annotations

import importlib.util
import subprocess
import sys
from pathlib import Path
from types import ModuleType

REPO = Path(__file__).resolve().parent.parent


def file_at(commit: str, path: str, directory: Path) -> Path:
    """``path`` (relative to the repository) as it was at ``commit``, written into
    ``directory``; returns the file written."""
    out = directory / (Path(path).stem + "_at_" + commit.replace("~", "_").replace("^", "_") + ".py")
    out.write_text(subprocess.run(["git", "show", f"{commit}:{path}"], cwd=REPO, capture_output=True, text=True,
                                  check=True).stdout)
    return out


def load(path: Path, name: str) -> ModuleType:
    """Import the file ``path`` as module ``name`` (registered: dataclasses look it up)."""
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[name] = mod
    spec.loader.exec_module(mod)
    return mod
