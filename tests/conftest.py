"""Shared test configuration.

The ``_no_leaks`` fixture (autouse) fails a test that leaves behind an open file descriptor
(pty, socket, pipe, file), a running thread or a python-can ``virtual`` channel, as
python-can's own ``test/conftest.py`` does for virtual channels (STYLE item 10). A test
that deliberately keeps something across tests must say so with
``@pytest.mark.allow_leaks``.

CPU-burner mode (issue 11): ``STICKSLIP_CPU_BURNERS=N`` (0-8, default 0) runs the session on
a machine loaded by N busy loops, one process each, as a user's laptop is when the
firmware process must share it. They start once per session in the main pytest process
(under pytest-xdist, the controller: the workers inherit the load, not N burners each),
before the first test, and are killed and reaped when the session ends; one that outlives
its kill fails the session. Each also ends itself after ``BURNER_MAX_S`` or as soon as
its parent is gone, so a killed session leaves no burner behind. The header names them and
the summary reports the CPU time they took. ``.ci/run`` runs the end-to-end process tests
once in this mode; wall-clock bounds there must hold on a loaded machine.

The summary ends with the machine's CPU time by kind over the session, steal included (the
share a shared virtual machine's hypervisor took back: wall-clock tests that fail at a high
steal ran on that much less CPU; BENCHMARKS.md "Test suite").

Bytecode: under ``PYTHONDONTWRITEBYTECODE`` the session compiles the package, the codecs
and the test files' rewritten asserts once for every process it starts, and removes that
bytecode at the end (:func:`_share_bytecode`).
"""

from __future__ import annotations

import importlib.util
import os
import shutil
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from types import ModuleType

import pytest

#: the environment variable of the CPU-burner mode, and its largest value
BURNERS_ENV = "STICKSLIP_CPU_BURNERS"
MAX_BURNERS = 8
#: a burner ends itself after this long (s), whatever happens to the session
BURNER_MAX_S = 1800.0
# a pure busy loop (what `python3 -c 'while 1: pass'` does), bounded: it looks at the clock
# and its parent every 100k iterations (~2 ms), so it still takes all of one core
_BURNER_CODE = (
    "import os, time\n"
    "parent, end = os.getppid(), time.monotonic() + {max_s!r}\n"
    "while time.monotonic() < end and os.getppid() == parent:\n"
    "    for _ in range(100_000):\n"
    "        pass\n"
)
_burners: list[subprocess.Popen[bytes]] = []
_burner_report: list[str] = []


def _burner_count(config: pytest.Config) -> int:
    raw = os.environ.get(BURNERS_ENV, "").strip()
    if not raw:
        return 0
    try:
        n = int(raw)
    except ValueError:
        n = -1
    if not 0 <= n <= MAX_BURNERS:
        raise pytest.UsageError(f"{BURNERS_ENV}={raw!r}: not a whole number of CPU burners in [0, {MAX_BURNERS}]")
    return n


def _is_xdist_worker(config: pytest.Config) -> bool:
    return hasattr(config, "workerinput")


def _cpu_seconds(pid: int) -> float:
    """User + system CPU time of ``pid`` so far (s; 0 if it cannot be read)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return 0.0


def _start_burners(session: pytest.Session) -> None:
    config = session.config
    n = _burner_count(config)
    if n == 0 or _is_xdist_worker(config):
        return
    code = _BURNER_CODE.format(max_s=BURNER_MAX_S)
    for _ in range(n):
        _burners.append(subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.DEVNULL,
                                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))


def pytest_report_header(config: pytest.Config) -> str | None:
    if not _burners:
        return None
    return f"CPU burners: {len(_burners)} ({BURNERS_ENV}), pids " + " ".join(str(p.pid) for p in _burners)


@pytest.hookimpl(tryfirst=True)
def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    if not _burners:
        return
    cpu = sum(_cpu_seconds(p.pid) for p in _burners)
    alive_before = sum(p.poll() is None for p in _burners)
    for p in _burners:
        if p.poll() is None:
            p.kill()
    leaked = []
    for p in _burners:
        try:
            p.wait(timeout=5.0)
        except subprocess.TimeoutExpired:
            leaked.append(p.pid)
    _burner_report.append(f"CPU burners: {len(_burners)} took {cpu:.0f} CPU-s; {alive_before} still burning at the "
                          f"end, killed and reaped")
    _burners.clear()
    if leaked:
        _burner_report.append(f"CPU burners outlived their kill: pids {leaked}")
        session.exitstatus = pytest.ExitCode.TESTS_FAILED


#: the machine's CPU time by kind when the session started (host.analysis.cpu_time.cpu_ticks)
_session_cpu: list[int] = []


@pytest.hookimpl(tryfirst=True)
def pytest_sessionstart(session: pytest.Session) -> None:
    _start_burners(session)
    if not _is_xdist_worker(session.config):
        from host.analysis.cpu_time import cpu_ticks

        _session_cpu[:] = cpu_ticks()


def pytest_terminal_summary(terminalreporter: pytest.TerminalReporter) -> None:
    for line in _burner_report:
        terminalreporter.write_line(line)
    if _session_cpu:
        from host.analysis.cpu_time import cpu_shares, cpu_ticks

        shares = cpu_shares(_session_cpu, cpu_ticks())
        if shares:
            # a shared virtual machine's hypervisor may take a share of its CPUs back: wall-clock
            # tests that fail at a high steal ran on a machine with that much less CPU
            terminalreporter.write_line(
                f"machine CPU over the session: {100 * (shares['user'] + shares['nice']):.0f} % user, "
                f"{100 * shares['system']:.0f} % system, {100 * shares['idle']:.0f} % idle, "
                f"{100 * shares['steal']:.0f} % steal (taken by the hypervisor)")


#: the one module of an entry-point plugin distribution whose asserts are still rewritten: our
#: own plugin (``stickslip_*`` fixtures)
_REWRITTEN_PLUGIN = "host.testing"


def _rewrite_tests_not_plugin_packages() -> list[str]:
    """Stop pytest rewriting the asserts of whole plugin *distributions*; returns the names
    unmarked.

    pytest marks for assertion rewriting every top-level package of every installed
    distribution that has a ``pytest11`` entry point. That is ours (``host.testing``, so
    ``protocol``, ``firmware_py``, ``host`` and ``virtual_board`` entire), hypothesis,
    xdist and any other plugin on the machine: ~180 modules, each parsed and rewritten
    again by every pytest process (the controller, both workers, the pytest runs the tests
    start), since under ``PYTHONDONTWRITEBYTECODE`` (CI) pytest caches none of it: 8.3 CPU-s a
    process measured, most of the 10.8 s before a session's first test. Rewriting only
    improves the message of a failing ``assert`` *in* those modules; the tests' own asserts
    (test files, conftest) and our plugin's are rewritten as before. Runs at this conftest's
    import, which pytest does after loading the plugins and before importing any test
    module. Uses pytest's private ``_must_rewrite`` set; without it, nothing changes."""
    import importlib.metadata

    hook = next((f for f in sys.meta_path if type(f).__name__ == "AssertionRewritingHook"), None)
    must = getattr(hook, "_must_rewrite", None)
    if not isinstance(must, set):
        return []
    try:
        from _pytest.config import _iter_rewritable_modules

        names = set(_iter_rewritable_modules(
            str(file) for dist in importlib.metadata.distributions()
            if any(ep.group == "pytest11" for ep in dist.entry_points) for file in dist.files or []))
    except (ImportError, OSError, ValueError):
        return []
    dropped = sorted(must & names)
    must.difference_update(names)
    if _REWRITTEN_PLUGIN.split(".")[0] in dropped:
        must.add(_REWRITTEN_PLUGIN)
    return dropped


_UNMARKED_FOR_REWRITE = _rewrite_tests_not_plugin_packages()

try:
    from hypothesis import HealthCheck, settings

    settings.register_profile(
        "stickslip",
        max_examples=60,
        deadline=None,
        database=None,  # no .hypothesis directory, no files left open between tests
        derandomize=True,  # the same examples on every run and machine: seeded, like every lock-step test
        suppress_health_check=[HealthCheck.too_slow],
    )
    settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "stickslip"))
except ImportError:  # pragma: no cover - hypothesis is a test dependency
    pass


#: the packages the tests' child processes import (boards, firmwares, CLI runs)
_PACKAGES = ("protocol", "firmware_py", "host", "virtual_board")


#: the ``__pycache__`` directories this session created (removed when it ends)
_pycache_made: list[Path] = []


def _share_bytecode(config: pytest.Config) -> None:
    """Under ``PYTHONDONTWRITEBYTECODE`` (CI sets it) no process of a session writes
    bytecode, so each compiled our package again: every child python the tests start
    (boards, firmwares, CLI runs: ~140 a session, 50-90 ms each), each worker's rewrite of
    the test files' asserts, and each process's ``compile`` of the generated codecs
    (~65 ms). The flag stops writing bytecode, not reading it: the session, before xdist
    starts its workers, compiles the package into its usual ``__pycache__`` directories
    (:mod:`compileall`; Python checks each entry against its source's mtime and size),
    writes the codecs' code cache there (``protocol.codegen``), rewrites the test files
    into ``tests/__pycache__``, and removes every directory it created when it ends, so the
    tree is left as found. Third-party packages keep the bytecode they were installed with.
    (A ``PYTHONPYCACHEPREFIX`` for the whole session was tried: it hides that installed
    bytecode, so a session with an empty prefix compiled numpy, scipy and the rest in every
    child: 179-205 CPU-s against 147 warm, BENCHMARKS.md "Test suite".)"""
    if _is_xdist_worker(config) or not os.environ.get("PYTHONDONTWRITEBYTECODE"):
        return
    import compileall
    import importlib.util

    roots = [Path(__file__).parent]
    for name in _PACKAGES:
        spec = importlib.util.find_spec(name)
        roots += [Path(p) for p in ((spec.submodule_search_locations or []) if spec else [])]
    before = {r: set(r.rglob("__pycache__")) for r in roots}
    for root in roots[1:]:
        compileall.compile_dir(root, quiet=1)
    import protocol.messages  # noqa: F401  (the codecs are generated at its import)
    from protocol.codegen import save_code_cache

    save_code_cache(force=True)
    _rewrite_test_files_once(config)
    for root in roots:
        _pycache_made.extend(sorted(set(root.rglob("__pycache__")) - before[root]))


def _rewrite_test_files_once(config: pytest.Config) -> None:
    """Rewrite the test files' asserts into ``tests/__pycache__`` here, once, rather than in
    both workers at the same time (each then reads the rewritten module; pytest reads a
    cached one even under ``PYTHONDONTWRITEBYTECODE``). Uses pytest's own rewriting
    functions; if they are not there (another pytest), the workers rewrite as before."""
    try:
        from _pytest.assertion import rewrite as rw

        state = config.stash[rw.assertstate_key]
        for fn in sorted(Path(__file__).parent.glob("test_*.py")):
            pyc = rw.get_cache_dir(fn) / (fn.name[:-3] + rw.PYC_TAIL)
            if rw._read_pyc(fn, pyc, state.trace) is None:
                pyc.parent.mkdir(parents=True, exist_ok=True)
                source_stat, co = rw._rewrite_test(fn, config)
                rw._write_pyc(state, co, source_stat, pyc)
    except (ImportError, AttributeError, KeyError, TypeError, OSError):
        return


def pytest_unconfigure(config: pytest.Config) -> None:
    while _pycache_made:
        shutil.rmtree(_pycache_made.pop(), ignore_errors=True)


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "allow_leaks: the test may leave fds/threads/CAN channels open")
    # pytest-xdist registers it too; without xdist (-p no:xdist) the group is a plain mark
    config.addinivalue_line("markers", "xdist_group(name): run on one xdist worker, whole (tests/conftest.py)")
    _burner_count(config)  # a bad STICKSLIP_CPU_BURNERS is a usage error before anything runs
    _share_bytecode(config)


#: test modules in order of their measured worker-seconds, heaviest first (BENCHMARKS.md, "Test
#: suite"); the modules not named follow in collection order. Only the balance of the two
#: workers depends on it, never what a test checks.
HEAVY_FIRST = (
    "test_fault_matrix.py", "test_processes.py", "test_e2e_processes.py", "test_closed_loop.py",
    "test_cli_host.py", "test_reference.py", "test_timing.py", "test_faults_processes.py",
    "test_readme_examples.py", "test_realtime.py", "test_sweep.py", "test_protocol_messages.py",
    "test_native.py", "test_protocol_can.py", "test_protocol_framing.py", "test_supervisor_campaign.py",
    "test_can_stack.py", "test_design.py",
)
_SHARED_SCOPES = ("module", "package", "class")


def _shares_a_fixture(item: pytest.Item) -> bool:
    """Does ``item`` use a fixture wider than a test (a module's stack, a module's sweep)?"""
    info = getattr(item, "_fixtureinfo", None)
    if info is None:
        return False
    return any(fd.scope in _SHARED_SCOPES for defs in info.name2fixturedefs.values() for fd in defs)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Balance the two xdist workers (``--dist loadgroup``, pyproject.toml) without changing
    any test: a module one of whose tests uses a module-scoped fixture (a shared process
    stack, a shared sweep) stays whole, in its own order, on one worker (an ``xdist_group``
    named after the file), as ``--dist loadfile`` kept every module; every other test is
    scheduled on its own. The queue is ordered longest first (the ``slow`` tests, then
    :data:`HEAVY_FIRST`), so that the two workers end together instead of one of them
    running a big module alone at the end."""
    by_file: dict[str, list[pytest.Item]] = {}
    for item in items:
        by_file.setdefault(item.path.name, []).append(item)
    for name, members in by_file.items():
        if any(_shares_a_fixture(i) for i in members):
            for i in members:
                if not i.get_closest_marker("xdist_group"):
                    i.add_marker(pytest.mark.xdist_group(name.removesuffix(".py")))
    rank = {name: n for n, name in enumerate(HEAVY_FIRST)}
    order = {id(item): n for n, item in enumerate(items)}

    def key(item: pytest.Item) -> tuple[int, int, int]:
        grouped = item.get_closest_marker("xdist_group") is not None
        slow = 0 if (item.get_closest_marker("slow") and not grouped) else 1
        return slow, rank.get(item.path.name, len(rank)), order[id(item)]

    items.sort(key=key)


def _open_fds() -> set[int]:
    try:
        names = os.listdir("/proc/self/fd")
    except FileNotFoundError:  # not Linux: nothing to compare
        return set()
    fds = set()
    for name in names:
        fd = int(name)
        try:
            os.fstat(fd)
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue  # the descriptor listdir itself used
        if "/mpl-data/fonts/" in target:
            continue  # matplotlib keeps its font files open in a process-wide cache, by design
        fds.add(fd)
    return fds


def _describe_fd(fd: int) -> str:
    try:
        return f"{fd} -> {os.readlink(f'/proc/self/fd/{fd}')}"
    except OSError:
        return str(fd)


def _virtual_channels() -> set[object]:
    try:
        from can.interfaces import virtual
    except ImportError:  # pragma: no cover
        return set()
    with virtual.channels_lock:
        return set(virtual.channels)


@pytest.fixture(autouse=True)
def _no_leaks(request: pytest.FixtureRequest) -> Iterator[None]:
    if request.node.get_closest_marker("allow_leaks"):
        yield
        return
    fds = _open_fds()
    threads = set(threading.enumerate())
    channels = _virtual_channels()
    yield
    # give closing threads (pty forwarders, servers) a moment to finish
    deadline = time.monotonic() + 2.0
    while True:
        new_threads = [t for t in threading.enumerate() if t not in threads and t.is_alive()]
        new_fds = _open_fds() - fds
        new_channels = _virtual_channels() - channels
        if not (new_threads or new_fds or new_channels) or time.monotonic() > deadline:
            break
        time.sleep(0.01)
    problems = []
    if new_fds:
        problems.append("file descriptors: " + ", ".join(_describe_fd(fd) for fd in sorted(new_fds)))
    if new_threads:
        problems.append("threads: " + ", ".join(t.name for t in new_threads))
    if new_channels:
        problems.append("python-can virtual channels: " + ", ".join(map(str, new_channels)))
    if problems:
        pytest.fail("test leaked " + "; ".join(problems), pytrace=False)


@pytest.fixture
def load_benchmark() -> Callable[[str], ModuleType]:
    """A loader of a script under ``benchmarks/`` by its name (``"settle_floor"``): they are
    scripts, not a package, and the tests that hold their figures import them this way."""
    def load(name: str) -> ModuleType:
        path = Path(__file__).resolve().parents[1] / "benchmarks" / f"{name}.py"
        spec = importlib.util.spec_from_file_location(name, path)
        assert spec is not None and spec.loader is not None
        mod = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(mod)
        return mod
    return load
