"""The optional compiled build (protocol.native, host.native): the same numbers as the
pure-Python path, loaded only for the sources it was built from, refused loudly otherwise.

The equivalence tests need a build of the present sources (``stickslip native build``;
.ci/run makes one and checks that it is active) and skip without one; the loader's rules
are tested on temporary directories and need none."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

from protocol import native

ROOT = Path(__file__).resolve().parent.parent

needs_build = pytest.mark.skipif(not native.status().active,
                                 reason=f"no compiled build active: {native.status().reason}")


def _run(args: list[str], *, pure: bool) -> str:
    env = dict(os.environ)
    if pure:
        env["STICKSLIP_NATIVE"] = "0"
    else:
        env.pop("STICKSLIP_NATIVE", None)
    proc = subprocess.run([sys.executable, "-m", "host.cli", *args], cwd=ROOT, env=env, capture_output=True,
                          text=True, timeout=120, stdin=subprocess.DEVNULL)
    assert proc.returncode == 0, proc.stderr
    return proc.stdout


# the argument sets BENCHMARKS.md's equivalence check names: U/f and Breguet-Clavel, PI and
# 2-DOF fine control, tick jitter, a mismatched stage without the rate limiter, 10 kHz
_MOVES = [
    ["--target", "1mm", "--seed", "1"],
    ["--target", "100nm", "--target", "-0.3mm", "--seed", "7", "--controller", "bc"],
    ["--target", "250um", "--target", "250.3um", "--seed", "3", "--fine", "2dof", "--jitter", "0.1"],
    ["--target", "20um", "--seed", "11", "--mismatch", "0.2", "--no-rate-limit"],
    ["--target", "50um", "--target", "-50um", "--seed", "5", "--tick-hz", "10000"],
]

# every move's `sim move --json` in one plain-Python process (one start-up, not five)
_PURE_MOVES = """
import contextlib, io, json, sys
from host.cli import main
from protocol import native
assert not native.status().active, native.status()
out = []
for move in json.loads(sys.argv[1]):
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        assert main(["sim", "move", *move, "--json"]) == 0
    out.append(buf.getvalue())
print(json.dumps(out))
"""


@needs_build
def test_compiled_and_pure_python_give_the_same_sim_move_bit_for_bit(capsys: pytest.CaptureFixture[str]) -> None:
    from host.cli import main

    env = dict(os.environ, STICKSLIP_NATIVE="0")
    proc = subprocess.run([sys.executable, "-c", _PURE_MOVES, json.dumps(_MOVES)], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=300, stdin=subprocess.DEVNULL)
    assert proc.returncode == 0, proc.stderr
    pure = json.loads(proc.stdout)
    assert len(pure) == len(_MOVES)
    for move, expected in zip(_MOVES, pure, strict=True):
        assert main(["sim", "move", *move, "--json"]) == 0  # here: this process runs the build
        compiled = capsys.readouterr().out
        targets = json.loads(compiled)["targets"]
        assert targets and all(t["reached"] for t in targets), (move, compiled)  # a real result
        assert compiled == expected, move


@needs_build
def test_a_process_loads_every_compiled_module_from_the_build() -> None:
    import firmware_py.firmware
    import virtual_board.board

    st = native.status()
    assert st.modules == native.COMPILED_MODULES
    for mod in (virtual_board.board, firmware_py.firmware):
        assert mod.__file__ is not None and mod.__file__.startswith(st.directory)
        assert mod.__file__.endswith(".so")
    out = json.loads(_run(["native", "status", "--json"], pure=True))
    assert out["active"] is False and out["reason"] == "disabled by STICKSLIP_NATIVE=0"
    out = json.loads(_run(["native", "status", "--json"], pure=False))
    assert out["active"] is True and out["directory"] == st.directory


def _copy_sources(dest: Path) -> Path:
    for pkg in native.PACKAGES:
        shutil.copytree(ROOT / pkg, dest / pkg, ignore=shutil.ignore_patterns("__pycache__", "*.so"))
    return dest


def test_the_digest_covers_every_byte_and_path_of_the_four_packages(tmp_path: Path) -> None:
    root = _copy_sources(tmp_path / "src")
    files = native.source_files(root)
    assert {f.relative_to(root).parts[0] for f in files} == set(native.PACKAGES)
    assert all(f.suffix == ".py" for f in files) and len(files) > 50
    d0 = native.source_digest(root)
    assert d0 == native.source_digest(ROOT)  # a copy is the same sources
    edited = root / "virtual_board" / "contact.py"
    edited.write_bytes(edited.read_bytes() + b"\n")
    d1 = native.source_digest(root)
    (root / "host" / "new_module.py").write_text("")
    d2 = native.source_digest(root)
    assert len({d0, d1, d2}) == 3
    assert native.build_dir(d0) != native.build_dir(d1)  # an edit never finds the old build


def _fake_build(directory: Path, digest: str, files: dict[str, str]) -> None:
    directory.mkdir(parents=True)
    for rel in files.values():
        (directory / rel).parent.mkdir(parents=True, exist_ok=True)
        (directory / rel).write_bytes(b"")
    (directory / native.MANIFEST).write_text(json.dumps({"digest": digest, "tag": native.build_tag(),
                                                         "files": files}))


def test_a_build_is_loaded_only_whole_and_only_for_its_own_sources(tmp_path: Path) -> None:
    digest = "ab" * 32
    files = {"virtual_board.plant": "virtual_board/plant.so", "x__mypyc": "x__mypyc.so"}
    good = tmp_path / "good"
    _fake_build(good, digest, files)
    loaded, reason = native._load_manifest(good, digest)
    assert reason == "loaded" and loaded == {k: str(good / v) for k, v in files.items()}
    # another digest (edited sources), another interpreter, a missing file, no manifest, junk
    assert native._load_manifest(good, "cd" * 32) == (None, f"the build in {good} is for other sources")
    other_tag = tmp_path / "tag"
    _fake_build(other_tag, digest, files)
    m = json.loads((other_tag / native.MANIFEST).read_text())
    (other_tag / native.MANIFEST).write_text(json.dumps(dict(m, tag="cpython-312-x86_64")))
    assert native._load_manifest(other_tag, digest)[0] is None
    (good / "virtual_board" / "plant.so").unlink()
    assert native._load_manifest(good, digest) == (None, f"the build in {good} lacks virtual_board/plant.so")
    assert native._load_manifest(tmp_path / "none", digest)[1].startswith("no build for these sources")
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / native.MANIFEST).write_text("{not json")
    assert native._load_manifest(junk, digest)[1].startswith(f"unreadable manifest in {junk}")


def _status_in_fresh_process(env: dict[str, str]) -> dict[str, object]:
    code = ("import json, dataclasses, protocol.native as n; "
            "print(json.dumps(dataclasses.asdict(n.status())))")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=env, capture_output=True, text=True,
                          timeout=60, stdin=subprocess.DEVNULL)
    assert proc.returncode == 0, proc.stderr
    result: dict[str, object] = json.loads(proc.stdout)
    return result


def test_a_fresh_process_without_a_build_runs_pure_python_and_says_why(tmp_path: Path) -> None:
    base = {k: v for k, v in os.environ.items() if k != "STICKSLIP_NATIVE"}
    st = _status_in_fresh_process(dict(base, STICKSLIP_NATIVE_DIR=str(tmp_path / "never-made")))
    assert st["active"] is False and st["modules"] == []
    assert st["reason"] == "no build for these sources (stickslip native build)"
    stale = tmp_path / "cache"
    _fake_build(native.build_dir("ef" * 32, stale), "ef" * 32, {"virtual_board.plant": "p.so"})
    st = _status_in_fresh_process(dict(base, STICKSLIP_NATIVE_DIR=str(stale)))
    assert st["active"] is False and st["digest"] == native.source_digest()
    assert st["reason"] == "no build for these sources (stickslip native build)"  # the stale one is ignored
    st = _status_in_fresh_process(dict(base, STICKSLIP_NATIVE="0"))
    assert st == {"active": False, "reason": "disabled by STICKSLIP_NATIVE=0", "directory": "", "digest": "",
                  "modules": []}


def test_a_build_that_cannot_be_written_fails_with_one_line_and_exit_1(tmp_path: Path) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    env = dict(os.environ, STICKSLIP_NATIVE_DIR=str(blocker / "cache"))  # a directory inside a file
    proc = subprocess.run([sys.executable, "-m", "host.cli", "native", "build"], cwd=ROOT, env=env,
                          capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL)
    assert proc.returncode == 1, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("stickslip: error: native build: ") and "Not a directory" in lines[0]
    assert not any(blocker.parent.glob("**/manifest.json"))
