"""Sweeps (issue 13): seeded, deterministic, and the same on every executor.

Tiny studies (short fine moves, ~30 ms of wall clock each) so the module stays a few
seconds on a busy machine; every pool, cluster and file a test opens is closed.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Any

import pytest

from host.analysis.sweep import StudyError, load_study, parse_study, read_rows, run_one, run_study
from host.analysis.sweep.execute import local_pool
from host.analysis.sweep.results import have_pyarrow
from host.analysis.sweep.run import TIMING

TINY: dict[str, Any] = {
    "study": {"name": "tiny", "seeds": 3},
    "scenario": {"targets": ["100nm", "150nm"], "noise_m": "1nm"},
    "axes": {"mismatch": [0.0, 0.3]},
}


def _strip(rows: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Rows without the wall-clock columns (the only ones two runs of one spec may differ in)."""
    return [{k: v for k, v in r.items() if k not in TIMING} for r in rows]


@pytest.fixture(scope="module")
def tiny() -> Any:
    return parse_study(TINY)


@pytest.fixture(scope="module")
def serial_rows(tiny: Any) -> list[dict[str, Any]]:
    return [run_one(s) for s in tiny.runs()]


# --- study files --------------------------------------------------------------------------

@pytest.mark.parametrize(("doc", "named"), [
    ({"study": {"seedz": 2}}, "seedz"),
    ({"studies": {}}, "studies"),
    ({"scenario": {"targets": ["1nm"], "tick_rate": 2e4}}, "tick_rate"),
    ({"scenario": {"targets": ["1nm"], "params": {"fine.kq": 1.0}}}, "fine.kq"),
    ({"scenario": {"targets": ["1nm"], "board": {"alpha": 1e-9}}}, "board.alpha"),
    ({"scenario": {"targets": ["1nm"]}, "axes": {"mismatch": {"values": [0.1], "step": 2}}}, "step"),
    ({"scenario": {"targets": ["1nm"]}, "axes": {"friction": [0.1]}}, "friction"),
    ({"scenario": {"targets": ["1nm"]}, "axes": {"missed_tick_rate": [0.6]}}, "missed_tick_rate"),
    ({"scenario": {"targets": ["1nm"]}, "axes": {"mismatch": [0.95]}}, "mismatch"),
    ({"scenario": {"targets": ["1nm"]}, "axes": {"params.fine.kp": [-1.0]}}, "fine.kp"),
    ({"scenario": {"targets": ["1nm"]}, "axes": {"noise_m": {"range": ["0nm", "5um"], "count": 2}}}, "noise_m"),
    ({"scenario": {"targets": ["1nm"]}, "axes": {"jitter": {"distribution": "normal", "low": 0, "high": 0.1,
                                                           "count": 2}}}, "normal"),
    ({"scenario": {"targets": ["1nm"]}, "study": {"keep": ["settle_ms"]}}, "settle_ms"),
    ({"scenario": {"targets": ["1nm"], "mismatch": 0.1}, "axes": {"mismatch": [0.2]}}, "mismatch"),
])
def test_a_bad_study_is_refused_naming_the_key(doc: dict[str, Any], named: str) -> None:
    doc.setdefault("scenario", {"targets": ["1nm"]})
    with pytest.raises(StudyError, match=named) as info:
        parse_study(doc)
    assert "\n" not in str(info.value)


def test_missed_ticks_are_an_axis_and_seeded() -> None:
    """A share of ticks a whole period late (the executive skips the slot after): the run
    counts them, the same seed misses the same ticks, and the fine step still arrives."""
    study = parse_study({"study": {"seeds": 1}, "scenario": {"targets": ["100nm"]},
                         "axes": {"missed_tick_rate": [0.0, 0.2]}})
    runs = list(study.runs())
    rows = [run_one(r) for r in runs]
    again = run_one(runs[1])
    assert rows[0]["missed_ticks"] == 0
    # 20 % of the ticks late: about 1/6 of the slots missed (a late tick and the one it skips)
    assert 0.12 < rows[1]["missed_ticks"] / (rows[1]["ticks"] + rows[1]["missed_ticks"]) < 0.22
    assert again["missed_ticks"] == rows[1]["missed_ticks"] and again["t0.settle_time_ms"] == rows[1]["t0.settle_time_ms"]
    assert rows[0]["success"] and rows[1]["success"]


def test_cli_bad_study_exits_2_with_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from host.cli import main

    bad = tmp_path / "bad.toml"
    bad.write_text('[scenario]\ntargets = ["1nm"]\nfriction = 0.2\n')
    assert main(["sweep", str(bad), "--out", str(tmp_path / "r.csv")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "'friction'" in err and "Traceback" not in err
    assert main(["sweep", str(tmp_path / "missing.toml")]) == 2
    assert "not found" in capsys.readouterr().err
    assert main(["sweep", "report", str(tmp_path / "none.csv")]) == 2
    assert main(["sweep", "--rerun", "abc"]) == 2
    assert not (tmp_path / "r.csv").exists()


def test_expansion_is_seeded_and_ids_are_stable(tmp_path: Path) -> None:
    doc = {"study": {"seeds": 2, "first_seed": 5, "seed": 3},
           "scenario": {"targets": ["10nm"]},
           "axes": {"params.fine.ki": {"range": [1000, 16000], "count": 3, "scale": "log"},
                    "noise_m": {"distribution": "uniform", "low": "0nm", "high": "5nm", "count": 2},
                    "controller": ["uf", "bc"]}}
    s = parse_study(doc)
    assert len(s) == 3 * 2 * 2 * 2 == len(list(s.runs()))
    assert s.axes[0].values == pytest.approx((1000.0, 4000.0, 16000.0))
    noise = s.axes[1].values
    assert all(0.0 <= v <= 5e-9 for v in noise) and noise == parse_study(doc).axes[1].values
    assert parse_study({**doc, "study": {**doc["study"], "seed": 4}}).axes[1].values != noise
    runs = list(s.runs())
    assert [r.seed for r in runs[:4]] == [5, 6, 5, 6]
    assert len({r.run_id for r in runs}) == len(runs)
    assert len({r.point_id for r in runs}) == len(runs) // 2
    assert [r.run_id for r in runs] == [r.run_id for r in parse_study(doc).runs()]
    # a study file says the same as its parsed document
    path = tmp_path / "s.toml"
    path.write_text('[study]\nseeds = 2\nfirst_seed = 5\nseed = 3\n[scenario]\ntargets = ["10nm"]\n'
                    '[axes]\n"params.fine.ki" = { range = [1000, 16000], count = 3, scale = "log" }\n'
                    'noise_m = { distribution = "uniform", low = "0nm", high = "5nm", count = 2 }\n'
                    'controller = ["uf", "bc"]\n')
    assert [r.run_id for r in load_study(path).runs()] == [r.run_id for r in runs]
    assert s.find(runs[7].run_id) == runs[7]


# --- the run function --------------------------------------------------------------------

def test_a_rerun_reproduces_its_row_exactly(tiny: Any, serial_rows: list[dict[str, Any]]) -> None:
    spec = list(tiny.runs())[4]
    again = run_one(tiny.find(spec.run_id))
    assert _strip([again]) == _strip([serial_rows[4]])
    row = serial_rows[4]
    assert row["p.mismatch"] == 0.3 and row["seed"] == 1 and row["success"] is True
    assert row["n_reached"] == 2 and row["fine_slip_events"] == 0 and row["faults"] == 0
    assert 0.0 < row["settle_max_ms"] < 10.0 and abs(row["final_error_max_nm"]) <= 2.48
    # the stage is the seed's: the same draw at every point with this mismatch
    assert row["stage.alpha_m_per_v"] != 1.565e-9
    assert serial_rows[1]["stage.alpha_m_per_v"] == 1.565e-9  # mismatch 0: nominal


def test_success_is_judged_on_the_true_position() -> None:
    """An interferometer whose counts are 1.30 nm (the firmware believes 1.24 nm): the
    firmware settles on its reading of 100 nm, the body is at 104.6 nm, outside the +-2.48 nm
    window on truth: not reached, not a success. The nominal interferometer succeeds."""
    rows = {}
    for count in (1.24e-9, 1.30e-9):
        s = parse_study({"scenario": {"targets": ["100nm"], "noise_m": 0.0, "board": {"count_m": count}}})
        rows[count] = run_one(next(s.runs()))
    assert rows[1.24e-9]["success"] and rows[1.24e-9]["t0.reached"]
    bad = rows[1.30e-9]
    assert not bad["success"] and not bad["t0.reached"] and bad["settle_max_ms"] is None
    assert bad["t0.final_error_nm"] == pytest.approx(100.0 - 100.0 * 1.30 / 1.24, abs=0.3)
    assert bad["t0.failed"] == ""  # the firmware itself saw nothing wrong


def test_cli_rerun_matches_the_stored_row(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from host.cli import main

    study = tmp_path / "s.toml"
    study.write_text('[study]\nseeds = 2\n[scenario]\ntargets = ["100nm"]\n[axes]\nmismatch = [0.2]\n')
    out = tmp_path / "r.csv"
    assert main(["sweep", str(study), "--out", str(out), "--workers", "1", "--json"]) == 0
    capsys.readouterr()
    rows, _ = read_rows(out)
    assert main(["sweep", "--rerun", rows[1]["run_id"], "--study", str(study), "--out", str(out), "--json"]) == 0
    assert '"check": "identical to the stored row"' in capsys.readouterr().out
    assert main(["sweep", "--rerun", "0123456789ab", "--study", str(study)]) == 2
    assert main(["sweep", "report", str(out), "--study", str(study)]) == 0
    text = capsys.readouterr().out
    assert "success 2/2 = 100.0%" in text and rows[0]["run_id"] in text
    pytest.importorskip("matplotlib")
    prefix = str(tmp_path / "rep")
    assert main(["sweep", "report", str(out), "--study", str(study), "--plot", prefix, "--traces", "1"]) == 0
    assert Path(f"{prefix}-settle.png").stat().st_size > 1000
    traces = list(tmp_path.glob("rep-worst-*.png"))  # the worst case's trace, re-run
    assert len(traces) == 1 and traces[0].stat().st_size > 1000
    assert traces[0].name[len("rep-worst-"):-4] in {r["run_id"] for r in rows}
    assert f"plot: {traces[0]}" in capsys.readouterr().out


# --- execution, files, resume ----------------------------------------------------------

@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_resume_after_an_interrupt_gives_the_uninterrupted_file(
        tmp_path: Path, tiny: Any, serial_rows: list[dict[str, Any]], suffix: str) -> None:
    if suffix == ".parquet" and not have_pyarrow():
        pytest.skip("pyarrow is not installed")
    full = tmp_path / f"full{suffix}"
    summary = run_study(tiny, full, progress=False)
    assert (summary.ran, summary.skipped, summary.successes, summary.interrupted) == (6, 0, 6, False)
    full_rows, kinds = read_rows(full)
    assert _strip(full_rows) == _strip(serial_rows)  # bit for bit through the file
    assert kinds["success"] == "bool" and kinds["p.mismatch"] == "float"

    part = tmp_path / f"part{suffix}"
    seen: list[str] = []

    def stop_after_two(row: dict[str, Any]) -> None:
        seen.append(row["run_id"])
        if len(seen) == 2:
            raise KeyboardInterrupt  # Ctrl-C as the second row arrives

    first = run_study(tiny, part, progress=False, batch=1, on_row=stop_after_two)
    assert first.interrupted and first.ran == 2
    assert [r["run_id"] for r in read_rows(part)[0]] == seen  # the finished rows are kept
    with pytest.raises(ValueError, match="exists"):
        run_study(tiny, part, progress=False)  # no silent overwrite without --resume
    seen.clear()
    second = run_study(tiny, part, resume=True, progress=False, on_row=lambda r: seen.append(r["run_id"]))
    assert (second.skipped, second.ran, second.interrupted) == (2, 4, False)
    assert len(set(seen)) == 4 and not set(seen) & {r["run_id"] for r in full_rows[:2]}
    assert _strip(read_rows(part)[0]) == _strip(full_rows)
    assert not part.with_name(part.name + ".parts").exists()
    # another study's rows are not resumed into
    other = parse_study({**TINY, "axes": {"mismatch": [0.1]}})
    with pytest.raises(ValueError, match="not runs of this study"):
        run_study(other, part, resume=True, progress=False)


def test_a_killed_study_keeps_its_flushed_parts(tmp_path: Path, tiny: Any,
                                                serial_rows: list[dict[str, Any]]) -> None:
    """Parts on disk are whole: a study killed between flushes resumes from them."""
    from host.analysis.sweep.results import ResultStore
    from host.analysis.sweep.run import columns_of

    out = tmp_path / "k.csv"
    store = ResultStore(out, columns_of(next(tiny.runs())), resume=False, flush_every=2)
    for row in serial_rows[:3]:
        store.add(row)  # two flushed as a part, the third lost with the "kill"
    del store
    resumed = run_study(tiny, out, resume=True, progress=False)
    assert (resumed.skipped, resumed.ran) == (2, 4)
    assert _strip(read_rows(out)[0]) == _strip(serial_rows)


def test_a_process_pool_gives_the_serial_rows(tmp_path: Path, tiny: Any,
                                              serial_rows: list[dict[str, Any]]) -> None:
    with local_pool(2) as pool:
        summary = run_study(tiny, tmp_path / "p.csv", executor=pool, workers=2, batch=2, progress=False)
    assert summary.ran == 6
    assert _strip(read_rows(tmp_path / "p.csv")[0]) == _strip(serial_rows)


def test_ctrl_c_on_a_pool_keeps_the_finished_rows_and_resumes(tmp_path: Path, tiny: Any,
                                                               serial_rows: list[dict[str, Any]]) -> None:
    seen: list[str] = []

    def ctrl_c_at_the_first_row(row: dict[str, Any]) -> None:
        seen.append(row["run_id"])
        if len(seen) == 1:
            raise KeyboardInterrupt

    out = tmp_path / "i.csv"
    with local_pool(2) as pool:
        first = run_study(tiny, out, executor=pool, workers=2, batch=1, progress=False,
                          on_row=ctrl_c_at_the_first_row)
    assert first.interrupted and 1 <= first.ran < 6  # the batches not started were cancelled
    kept = read_rows(out)[0]
    assert sorted(r["run_id"] for r in kept) == sorted(seen)  # what finished is on disk
    with local_pool(2) as pool:
        second = run_study(tiny, out, executor=pool, workers=2, resume=True, progress=False)
    assert (second.skipped, second.ran) == (first.ran, 6 - first.ran)
    assert _strip(read_rows(out)[0]) == _strip(serial_rows)


def _children() -> list[str]:
    import psutil

    return [" ".join(p.cmdline()) for p in psutil.Process().children(recursive=True)]


# dask.distributed keeps two things for the life of the process, by design: its offload
# thread ("Dask-Offload") and multiprocessing's resource tracker (a child process and its
# pipe), both made on first use. The conftest's leak check would count them; this test
# checks instead that everything else it started (the cluster's scheduler, nannies and
# worker processes, the client) is gone.
@pytest.mark.allow_leaks
def test_a_dask_local_cluster_gives_the_serial_rows(tmp_path: Path, tiny: Any,
                                                    serial_rows: list[dict[str, Any]]) -> None:
    import threading

    distributed = pytest.importorskip("distributed", reason="dask.distributed is not installed")
    threads = set(threading.enumerate())
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                                  dashboard_address=None) as cluster, distributed.Client(cluster) as client:
        assert len(client.scheduler_info()["workers"]) == 2
        summary = run_study(tiny, tmp_path / "d.csv", executor=client.get_executor(), workers=2, batch=2,
                            progress=False)
        # the command line on the same cluster, through --scheduler
        from host.cli import main

        study = tmp_path / "tiny.toml"
        study.write_text('[study]\nseeds = 3\n[scenario]\ntargets = ["100nm", "150nm"]\nnoise_m = "1nm"\n'
                         '[axes]\nmismatch = [0.0, 0.3]\n')
        assert main(["sweep", str(study), "--out", str(tmp_path / "cli.csv"), "--scheduler",
                     cluster.scheduler_address, "--json"]) == 0
    assert summary.ran == 6
    assert _strip(read_rows(tmp_path / "d.csv")[0]) == _strip(serial_rows)
    assert _strip(read_rows(tmp_path / "cli.csv")[0]) == _strip(serial_rows)
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        left = [t.name for t in threading.enumerate() if t not in threads and t.is_alive()]
        children = [c for c in _children() if "resource_tracker" not in c]
        if not children and all(n.startswith("Dask-Offload") for n in left):
            break
        time.sleep(0.05)
    assert not children, children
    assert all(n.startswith("Dask-Offload") for n in left), left


# --- report ---------------------------------------------------------------------------------

def test_wilson_interval_and_quantiles() -> None:
    from host.analysis.sweep.report import quantile, wilson

    lo, hi = wilson(0, 10)
    assert lo == 0.0 and hi == pytest.approx(0.2775, abs=1e-4)
    lo, hi = wilson(10, 10)
    assert hi == 1.0 and lo == pytest.approx(0.7225, abs=1e-4)
    lo, hi = wilson(50, 100)
    assert (lo, hi) == (pytest.approx(0.4038, abs=1e-4), pytest.approx(0.5962, abs=1e-4))
    assert wilson(0, 0) == (0.0, 1.0)
    assert quantile([4.0, 1.0, 3.0, 2.0], 0.5) == 2.5 and quantile([], 0.5) is None
    assert quantile([1.0, 2.0], 1.0) == 2.0


def test_summary_points_worst_cases_and_best_point(tmp_path: Path) -> None:
    from host.analysis.sweep.report import format_summary, plot_settle, plot_success_map, summarize

    def row(i: int, kp: float, ok: bool, settle: float | None) -> dict[str, Any]:
        return {"run_id": f"r{i}", "point_id": f"k{kp}", "index": i, "seed": i % 2, "p.params.fine.kp": kp,
                "p.mismatch": 0.1, "success": ok, "settle_max_ms": settle, "efficiency": 0.5,
                "n_reached": 1 if ok else 0, "fine_slip_events": 0, "faults": 0, "error": "",
                "t0.failed": "" if ok else "MOVE_HUNTING"}

    rows = [row(0, 1.0, True, 2.0), row(1, 1.0, True, 3.0), row(2, 2.0, True, 1.0), row(3, 2.0, False, None),
            row(4, 3.0, True, 2.5), row(5, 3.0, True, 2.6)]
    s = summarize(rows, worst=2)
    assert (s["runs"], s["successes"]) == (6, 5) and s["axes"] == ["params.fine.kp", "mismatch"]
    by = {p["params.fine.kp"]: p for p in s["points"]}
    assert by[2.0]["success_rate"] == 0.5 and by[2.0]["settle_worst_ms"] is None
    assert by[1.0]["settle_worst_ms"] == 3.0 and by[1.0]["settle_p50_ms"] == 2.5
    assert s["best_point"]["params.fine.kp"] == 3.0  # all succeed, worst case 2.6 ms < 3.0 ms
    assert [w["run_id"] for w in s["worst"]] == ["r3", "r1"] and s["worst"][0]["failed"] == "MOVE_HUNTING"
    text = "\n".join(format_summary(s, "t.toml"))
    assert "r3  FAIL" in text and "--study t.toml" in text
    pytest.importorskip("matplotlib")
    plot_success_map(s, "params.fine.kp", "mismatch", str(tmp_path / "m.png"))
    plot_settle(rows, "params.fine.kp", str(tmp_path / "s.png"))
    assert (tmp_path / "m.png").stat().st_size > 1000 and (tmp_path / "s.png").stat().st_size > 1000


def test_floats_survive_csv_bit_for_bit(tmp_path: Path) -> None:
    from host.analysis.sweep.results import ResultStore

    values = [0.1 + 0.2, math.pi * 1e-9, 5e-324, -0.0]
    cols = {"run_id": "str", "index": "int", "x": "float", "ok": "bool", "why": "str"}
    with ResultStore(tmp_path / "f.csv", cols, resume=False) as store:
        for i, v in enumerate(values):
            store.add({"run_id": f"r{i}", "index": i, "x": v, "ok": i % 2 == 0, "why": ""})
        store.add({"run_id": "r9", "index": 9, "x": None, "ok": None, "why": "a, \"quoted\" reason"})
    rows, _ = read_rows(tmp_path / "f.csv")
    assert [r["x"] for r in rows[:4]] == values and math.copysign(1.0, rows[3]["x"]) == -1.0
    assert rows[4] == {"run_id": "r9", "index": 9, "x": None, "ok": None, "why": "a, \"quoted\" reason"}


def test_keep_chooses_the_metric_columns_and_always_keeps_the_judgement() -> None:
    from host.analysis.sweep.run import columns_of

    s = parse_study({**TINY, "study": {"keep": ["settle_max_ms"]}})
    cols = columns_of(next(s.runs()))
    assert {"run_id", "point_id", "seed", "p.mismatch", "settle_max_ms", "success", "error"} <= set(cols)
    assert "t0.reached" not in cols and "wall_s" not in cols
    assert "t1.settle_time_ms" in columns_of(next(parse_study({**TINY, "study": {"keep": ["targets"]}}).runs()))
