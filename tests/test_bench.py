"""``stickslip bench`` machinery on tiny workloads: structure and sanity, never speed.

No speed target is asserted anywhere (the CI machine is shared); these tests check that
the numbers are there, finite, positive, consistent (median between min and max, one
sample per repeat, ratios from the same repeats), that the plant baseline really ran
with one BLAS thread, and that solve_ivp met the accuracy bound the output states.
"""

from __future__ import annotations

import math
from typing import Any

import pytest

from host.analysis import bench, cpu_time
from host.analysis.bench_codec import framed_roundtrip
from host.cli import main
from host.cli.bench import _rows
from protocol import native
from protocol.messages import spec

TINY = bench.Workload(repeats={"codec": 2, "plant": 2, "lockstep": 2, "wallclock": 1}, sample_s=0.003,
                      ivp_pieces=4, lockstep_targets_m=(1e-7,), quick=True)
REPEATS = 3  # overrides TINY's 2: the override must be honoured by every part


@pytest.fixture(scope="module")
def data() -> dict[str, Any]:
    return bench.run_bench(parts=("codec", "plant", "lockstep"), repeats=REPEATS, workload=TINY,
                           command="test")


def _stats(s: dict[str, Any], n: int = REPEATS) -> None:
    assert set(s) == {"median", "min", "max", "n", "samples"}
    assert s["n"] == n == len(s["samples"])
    assert all(math.isfinite(v) and v > 0 for v in s["samples"])
    assert s["min"] <= s["median"] <= s["max"]
    assert s["min"] == min(s["samples"]) and s["max"] == max(s["samples"])


def _common(part: dict[str, Any]) -> None:
    assert part["repeats"] == REPEATS and part["order"] == "interleaved"
    assert part["enough_repeats"] is False and "fewer than the 5" in part["note"]
    assert len(part["loadavg_start"]) == 3 and len(part["loadavg_end"]) == 3
    _shares(part["cpu_shares"])
    assert part["elapsed_s"] > 0


def _shares(shares: dict[str, float]) -> None:
    """A part's (or the run's) CPU time by kind: every kind of /proc/stat, shares of one whole."""
    assert tuple(shares) == cpu_time.CPU_KINDS
    assert all(0.0 <= v <= 1.0 for v in shares.values())
    assert sum(shares.values()) == pytest.approx(1.0, abs=1e-3)  # (each rounded to 1e-4)
    assert shares["user"] + shares["system"] > 0.0  # the part itself ran


def test_cpu_shares_of_two_readings() -> None:
    start = [100, 0, 20, 500, 0, 0, 0, 30]
    end = [160, 0, 30, 510, 0, 0, 0, 50]  # 100 ticks: 60 user, 10 system, 10 idle, 20 steal
    assert cpu_time.cpu_shares(start, end) == {"user": 0.6, "nice": 0.0, "system": 0.1, "idle": 0.1, "iowait": 0.0,
                                            "irq": 0.0, "softirq": 0.0, "steal": 0.2}
    assert cpu_time.cpu_shares(start, start) == {} and cpu_time.cpu_shares([], end) == {}
    now = cpu_time.cpu_ticks()
    assert len(now) == len(cpu_time.CPU_KINDS) and all(v >= 0 for v in now)


def test_run_metadata(data: dict[str, Any]) -> None:
    assert data["parts"] == ["codec", "plant", "lockstep"] and "wallclock" not in data
    assert data["quick"] is True and data["repeats_override"] == REPEATS and data["command"] == "test"
    assert data["cpu_count"] >= 1 and data["python"].count(".") == 2 and data["date_utc"].endswith("+00:00")
    assert len(data["loadavg_start"]) == 3 and len(data["loadavg_end"]) == 3
    _shares(data["cpu_shares"])
    assert f"CPU steal {data['cpu_shares']['steal'] * 100:.0f} %" in _rows(data)[0][1]
    assert all("num_threads" in lib for lib in data["blas_default"])


def test_codec_part(data: dict[str, Any]) -> None:
    c = data["codec"]
    _common(c)
    assert set(c["paths"]) == {"codec", "deframer", "floor"}
    for p in c["paths"].values():
        _stats(p["fps"])
        _stats(p["cpu_fps"])
        _stats(p["us_per_frame"])
        assert p["frames_per_sample"] > 0
    for key in ("codec_over_floor", "floor_over_codec", "codec_over_floor_cpu", "deframer_over_floor"):
        _stats(c[key])
    # the ratios are per repeat, and the two directions are reciprocal sample by sample
    for a, b in zip(c["codec_over_floor"]["samples"], c["floor_over_codec"]["samples"], strict=True):
        assert a * b == pytest.approx(1.0)
    fps = c["paths"]["codec"]["fps"]["samples"]
    floor = c["paths"]["floor"]["fps"]["samples"]
    assert c["codec_over_floor"]["samples"] == pytest.approx([x / y for x, y in zip(fps, floor, strict=True)])
    assert c["acceptance"]["codec_over_floor_min"] == 0.5 and isinstance(c["acceptance"]["met"], bool)


def test_plant_part(data: dict[str, Any]) -> None:
    p = data["plant"]
    _common(p)
    assert p["blas_threads"] == 1 and p["blas_threads_after"] == 1
    assert p["blas"] and all(lib["num_threads"] == 1 for lib in p["blas"] if lib["user_api"] == "blas")
    assert p["pieces"]["count"] == TINY.ivp_pieces
    assert set(p["paths"]) == {"modal", "expm", "ivp"}
    for path in p["paths"].values():
        _stats(path["pieces_per_s"])
        _stats(path["cpu_pieces_per_s"])
        assert path["pieces_per_sample"] >= TINY.ivp_pieces
        assert 0 < path["max_error_m"] < 1e-18  # all three are (near) exact
    for key in ("modal_over_expm", "modal_over_ivp", "modal_over_expm_cpu", "modal_over_ivp_cpu"):
        _stats(p[key])
    ivp = p["paths"]["ivp"]
    modal_err = p["paths"]["modal"]["max_error_m"]
    assert ivp["equal_accuracy"] is True
    assert ivp["max_error_m"] <= ivp["error_bound_m"]
    floor = bench.ULP_FLOOR * math.ulp(p["max_abs_x_sub_m"])
    assert ivp["error_bound_m"] == pytest.approx(bench.EQUAL_ACCURACY_FACTOR * max(modal_err, floor))
    assert ivp["error_over_modal"] == pytest.approx(ivp["max_error_m"] / modal_err)
    # the timed tolerance is the last one tried and the only one within the bound (loosest first)
    tried = ivp["tolerances_tried"]
    assert tried[-1]["rtol"] == ivp["rtol"] and tried[-1]["max_error_m"] == ivp["max_error_m"]
    assert tried[-1]["within_bound"] and not any(t["within_bound"] for t in tried[:-1])
    assert len(ivp["atol"]) == 4 and all(a > 0 for a in ivp["atol"])


def test_lockstep_part(data: dict[str, Any]) -> None:
    ls = data["lockstep"]
    _common(ls)
    assert ls["deterministic"] and ls["targets_reached"]
    assert ls["ticks"] > 0 and ls["sim_time_s"] > 0 and ls["tick_hz"] == 20_000
    # with a compiled build loaded, the pure-Python protocol path runs beside it (a child
    # process) and must give the same reports
    assert ls["native"]["active"] is native.status().active
    pure = {"protocol_pure_python"} if ls["native"]["active"] else set()
    assert set(ls["paths"]) == {"protocol", "direct"} | pure
    if pure:
        assert ls["pure_python_identical"] is True
        _stats(ls["native_over_pure_python_cpu"])
        assert ls["paths"]["protocol_pure_python"]["ticks"] == ls["ticks"]
    for path in ls["paths"].values():
        for key in ("wall_us_per_tick", "cpu_us_per_tick", "thread_cpu_us_per_tick", "rtf", "cpu_rtf"):
            _stats(path[key])
        # RTF and us/tick come from the same samples: rtf = sim_s / (us_per_tick * ticks)
        for rtf, us in zip(path["rtf"]["samples"], path["wall_us_per_tick"]["samples"], strict=True):
            assert rtf == pytest.approx(path["sim_time_s"] / (us * 1e-6 * path["ticks"]))
    _stats(ls["direct_over_protocol"])
    _stats(ls["direct_over_protocol_cpu"])
    assert ls["acceptance"]["protocol_rtf_min"] == 2.0


def test_table_has_one_line_per_part(data: dict[str, Any]) -> None:
    rows = _rows(data)
    keys = [k for k, _ in rows]
    assert keys[:4] == ["run", "codec", "plant", "lock-step"] and "note" in keys
    assert all(v and "nan" not in v for _, v in rows)


def test_interleave_order_and_repeats() -> None:
    calls: list[str] = []

    def path(name: str, units: float) -> Any:
        def run() -> float:
            calls.append(name)
            return units
        return run

    runs = bench.interleave([("a", path("a", 1.0)), ("b", path("b", 2.0))], 3)
    assert calls == ["a", "b"] * 3  # A B A B A B, not A A A B B B
    assert [t.units for t in runs["b"]] == [2.0] * 3
    with pytest.raises(ValueError):
        bench.interleave([("a", path("a", 1.0))], 0)


def test_summary_and_ratios() -> None:
    s = bench.summary([3.0, 1.0, 2.0])
    assert (s["median"], s["min"], s["max"], s["samples"]) == (2.0, 1.0, 3.0, [3.0, 1.0, 2.0])
    assert bench.ratio_summary([2.0, 9.0], [1.0, 3.0])["samples"] == [2.0, 3.0]


def test_framed_roundtrip_is_the_public_codec() -> None:
    msg = framed_roundtrip(7, spec("ADVANCE"), {"time_ns": 42})
    assert msg.name == "ADVANCE" and msg["time_ns"] == 42 and msg.seq == 7


@pytest.mark.parametrize("bad", ["0", "-2", "x", "1.5"])
def test_repeats_must_be_a_positive_integer(bad: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["bench", "--repeats", bad])
    assert exc.value.code == 2
    assert "--repeats" in capsys.readouterr().err
    with pytest.raises(ValueError, match="repeats"):
        bench.run_bench(parts=("codec",), repeats=0)


def test_the_wall_clock_part_compares_every_rate_with_its_own_baselines(monkeypatch: pytest.MonkeyPatch) -> None:
    """Each rate's missed ticks and p99 are divided by an empty task's and a naive loop's at
    that same rate (issue 11: "same tick source, same run"), repeat by repeat; before, every
    rate was divided by the 2 kHz baselines, so ``--rates 5kHz`` compared 5 kHz with 2 kHz."""
    from host.analysis import bench_realtime as br

    fw = {2_000.0: (4, 40.0, 5.5), 10_000.0: (12, 60.0, 2.0)}  # missed ticks, p99 us, settle ms
    base = {2_000.0: (2, 100.0), 10_000.0: (3, 400.0)}  # empty's missed ticks, naive's p99 us
    rec = {"sched": "SCHED_OTHER", "fine_steps": 10, "fine_reached": 10, "control_mean_us": 11.0,
           "stale_fraction": 0.01, "settle_ms_max": 7.0}

    where: list[tuple[str, Any]] = []  # (path, isolate / cpu) as each ran

    def firmware_run(r: float, seconds: float, extra: tuple[str, ...] = (), isolate: bool = False) -> dict[str, Any]:
        where.append(("firmware", isolate))
        m, p99, settle = fw[r]
        return {"ticks": 1000, "missed_ticks": m, "missed_fraction": m / (1000 + m), "p99_us": p99,
                "settle_ms_median": settle, "settle_from_sample_ms_median": settle + 0.5, **rec}

    def empty_task_run(r: float, seconds: float, cpu: int | None = None) -> dict[str, float]:
        where.append(("empty", cpu))
        m = base[r][0]
        return {"ticks": 1000, "missed_ticks": m, "missed_fraction": m / (1000 + m), "p99_us": 1.0}

    monkeypatch.setattr(br, "firmware_run", firmware_run)
    monkeypatch.setattr(br, "empty_task_run", empty_task_run)
    def naive_sleep_loop(r: float, seconds: float, cpu: int | None = None) -> dict[str, float]:
        where.append(("naive", cpu))
        return {"ticks": 1000, "p99_us": base[r][1]}

    monkeypatch.setattr(br, "naive_sleep_loop", naive_sleep_loop)
    w = bench.wallclock_part(2, 0.01, (2_000.0, 10_000.0))
    assert w["isolated"] is None and {x for _, x in where} == {False, None}
    assert set(w["paths"]) == {"firmware@2000", "empty@2000", "naive@2000",
                               "firmware@10000", "empty@10000", "naive@10000"}
    b2, b10 = w["by_rate"]["2000"], w["by_rate"]["10000"]
    assert b2["missed_over_empty"]["median"] == pytest.approx(2.0)
    assert b10["missed_over_empty"]["median"] == pytest.approx(4.0)
    assert b2["p99_over_naive"]["median"] == pytest.approx(0.40)
    assert b10["p99_over_naive"]["median"] == pytest.approx(0.15)
    assert b2["meets"] == {"missed_over_empty": True, "p99_over_naive": False, "settle_ms": False,
                           "missed_fraction": True}
    assert b10["meets"] == {"missed_over_empty": False, "p99_over_naive": True, "settle_ms": True,
                            "missed_fraction": True}
    # the settle from the newest truth sample before the command is reported beside, never judged
    assert b2["settle_from_sample_ms_median"] == pytest.approx(6.0)
    assert b10["settle_from_sample_ms_median"] == pytest.approx(2.5)
    assert w["ratios_at_hz"] == 2_000.0 and w["p99_over_naive"] == b2["p99_over_naive"]
    assert w["proposed_default_hz"] == 10_000.0
    w5 = bench.wallclock_part(1, 0.01, (10_000.0,))  # the default not measured: the first rate's
    assert w5["ratios_at_hz"] == 10_000.0 and w5["missed_over_empty"]["median"] == pytest.approx(4.0)
    rows = dict(_rows({"parts": ["wallclock"], "date_utc": "now", "python": "3.11", "cpu_count": 2,
                       "loadavg_start": [0.1], "loadavg_end": [0.2], "quick": False, "wallclock": {**w, "repeats": 2, "enough_repeats": True,
                                                             "loadavg_start": [0.1], "loadavg_end": [0.2]}}))
    assert "p99 / naive x0.15" in rows["baselines 10 kHz"] and "settle_ms met" in rows["baselines 10 kHz"]
    assert "settle 2.00 ms median (worst run 7.00; 2.50 from the newest truth sample" in rows["firmware 10 kHz"]
    # --isolate: every firmware run isolated, and its baselines on the firmware's CPU alone
    monkeypatch.setattr(br.os, "sched_getaffinity", lambda pid: {0, 1, 2})
    where.clear()
    wi = bench.wallclock_part(1, 0.01, (2_000.0,), isolate=True)
    assert wi["isolated"] == {"firmware_cpu": 2, "other_cpus": [0, 1]}
    assert where == [("firmware", True), ("empty", 2), ("naive", 2)]
    assert "isolated: each firmware on CPU 2 alone" in wi["what"]
