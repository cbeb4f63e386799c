"""Stages that differ from the model (issue 9, item 5): the plant's gain and pole scales,
stage files, seeded mismatch draws and ``stickslip sim move --stage/--mismatch``."""

from __future__ import annotations

import json
import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import numpy as np
import pytest
import scipy.linalg

from virtual_board import BoardConfig, VirtualBoard
from virtual_board.plant import SubStepPlant, state_space
from virtual_board.stage import MISMATCH_KEYS, draw_mismatch, load_stage

QUIET = BoardConfig(noise_rms_m=0.0, watchdog_timeout_s=0.0, drive_lease_periods=0)


def _board(**changes: Any) -> VirtualBoard:
    return VirtualBoard(replace(QUIET, **changes), seed=0)


# ------------------------------------------------------------------ plant scales
def test_unit_scales_are_the_chapters_plant_bit_for_bit() -> None:
    nominal, scaled = SubStepPlant(), SubStepPlant(1.0, 1.0)
    assert scaled._modes == nominal._modes and scaled._cv == nominal._cv
    assert scaled.dc_gain_m_per_v == nominal.dc_gain_m_per_v
    assert scaled.eigenvalues == nominal.eigenvalues


def test_scales_multiply_the_static_gain_and_every_pole() -> None:
    nominal, scaled = SubStepPlant(), SubStepPlant(1.3, 0.6)
    assert scaled.dc_gain_m_per_v == pytest.approx(1.3 * 0.9469911e-9, rel=1e-6)
    for mine, theirs in zip(scaled.eigenvalues, nominal.eigenvalues, strict=True):
        assert mine == pytest.approx(0.6 * theirs, rel=1e-15)


def test_scaled_modal_update_equals_the_matrix_exponential_of_the_scaled_model() -> None:
    # a 10 us piece from rest at 40 V rising 1e6 V/s: exact against expm of
    # [[kA, gkB, 0], [0, 0, 1], [0, 0, 0]] (the augmented system of a linear input)
    a, b, c, _ = state_space(0.7, 2.5)
    h, u0, rate = 1e-5, 40.0, 1e6
    aug = np.zeros((6, 6))
    aug[:4, :4], aug[:4, 4], aug[4, 5] = a * h, b[:, 0] * h, h
    x = (scipy.linalg.expm(aug) @ np.array([0, 0, 0, 0, u0, rate]))[:4]
    plant = SubStepPlant(0.7, 2.5)
    plant.advance(h, u0, rate)
    assert plant.x_sub() == pytest.approx(float((c @ x)[0]), rel=1e-9)


def test_gain_scale_1p2_gives_1p2_times_the_static_deflection() -> None:
    def deflection(**changes: Any) -> tuple[float, float]:
        board = _board(**changes)
        board.drive_dc(100.0, 1e-3)  # 1e5 V/s: sticks
        board.advance_to(30e-3)  # 150 time constants of the dominant pole at 0.2 ms
        assert board.contact.w == 0.0
        return board.plant.x_sub(), board.amplifier.v

    x_nom, volts = deflection()
    x_12, _ = deflection(plant_gain_scale=1.2)
    assert x_nom == pytest.approx(0.9469911e-9 * volts, rel=1e-6)  # 94.70 nm at 100 V
    assert x_12 / x_nom == pytest.approx(1.2, rel=1e-9)  # 113.64 nm
    # the pole scale leaves the static deflection alone
    x_k, _ = deflection(plant_pole_scale=0.5)
    assert x_k / x_nom == pytest.approx(1.0, rel=1e-9)


def _t63(pole_scale: float) -> float:
    """Time (s) for x_sub to reach 1 - 1/e of its final value after a 1 V jump."""
    board = _board(plant_pole_scale=pole_scale)
    board.drive_dc(1.0, 0.0)  # at the slew: the jump takes 40 ns
    dt = 0.5e-6 / pole_scale
    t, prev = 0.0, 0.0
    while True:
        board.advance_to(t + dt)
        frac = board.plant.x_sub() / (board.plant.dc_gain_m_per_v * board.amplifier.v)
        if frac >= 1.0 - math.exp(-1.0):
            return t + dt * ((1.0 - math.exp(-1.0)) - prev) / (frac - prev)
        t, prev = t + dt, frac


def test_pole_scale_divides_the_step_response_time_constant() -> None:
    nominal = _t63(1.0)
    # the dominant pole -5,132 rad/s (195 us), lengthened by the faster modes: 200.2 us
    assert nominal == pytest.approx(200.2e-6, rel=0.005)
    for k in (2.0, 0.5, 1.37):
        assert _t63(k) == pytest.approx(nominal / k, rel=1e-3)


def test_scales_are_validated() -> None:
    for key in ("plant_gain_scale", "plant_pole_scale"):
        for bad in (0.05, 11.0, math.nan):
            with pytest.raises(ValueError, match=f"board config {key}="):
                BoardConfig(**{key: bad})  # type: ignore[arg-type]


# ------------------------------------------------------------------ stage files
def _write(tmp_path: Path, text: str | bytes, name: str = "stage.toml") -> Path:
    path = tmp_path / name
    if isinstance(text, bytes):
        path.write_bytes(text)
    else:
        path.write_text(text)
    return path


def test_load_stage_reads_a_board_table(tmp_path: Path) -> None:
    path = _write(tmp_path, "[board]\nalpha_m_per_v = 1.8e-9\nu0_v = 30\nplant_gain_scale = 1.2\n"
                            "plant_pole_scale = 0.8\nfriction_variation = 0.15\ndac_bits = 14\n")
    cfg = load_stage(path)
    assert cfg == replace(BoardConfig(), alpha_m_per_v=1.8e-9, u0_v=30.0, plant_gain_scale=1.2,
                          plant_pole_scale=0.8, friction_variation=0.15, dac_bits=14)
    assert type(cfg.u0_v) is float and type(cfg.dac_bits) is int  # a TOML integer for a float field
    assert load_stage(_write(tmp_path, "[board]\n", "empty.toml")) == BoardConfig()


@pytest.mark.parametrize(("text", "error"), [
    ("[board]\nstik_limit = 1.0\n", "[board]: unknown board config key 'stik_limit'"),
    ("[board]\nu0_v = 30\n[firmware]\ntick_hz = 2000\n",
     "unknown top-level key 'firmware' (a stage file has only a [board] table)"),
    ("title = 'x'\n", "unknown top-level key 'title' (a stage file has only a [board] table)"),
    ("", "no [board] table"),
    ("board = 3\n", "no [board] table"),
    ("[board]\nu0_v = true\n", "[board]: board config u0_v=True is not a number"),
    ("[board]\nu0_v = '35V'\n", "[board]: board config u0_v='35V' is not a number"),
    ("[board]\nplant_gain_scale = 20.0\n", "[board]: board config plant_gain_scale=20.0 outside [0.1, 10]"),
])
def test_load_stage_refuses_with_one_line_naming_the_problem(tmp_path: Path, text: str, error: str) -> None:
    path = _write(tmp_path, text)
    with pytest.raises(ValueError) as info:
        load_stage(path)
    assert str(info.value) == f"stage file {str(path)!r}: {error}"


def test_load_stage_refuses_binary_directories_missing_and_non_toml_files(tmp_path: Path) -> None:
    def message(path: Path) -> str:
        with pytest.raises(ValueError) as info:
            load_stage(path)
        return str(info.value)

    binary = _write(tmp_path, bytes(range(256)) * 4, "stage.bin")
    assert message(binary) == f"stage file {str(binary)!r}: not a TOML text file (not UTF-8; binary?)"
    assert message(tmp_path) == f"stage file {str(tmp_path)!r}: is a directory, not a TOML file"
    missing = tmp_path / "nope.toml"
    assert message(missing) == f"stage file {str(missing)!r}: not found"
    garbage = _write(tmp_path, "this is = not [toml\n", "garbage.toml")
    assert message(garbage).startswith(f"stage file {str(garbage)!r}: not valid TOML (")
    nul = _write(tmp_path, b"[board]\nu0_v = 3\x00\n", "nul.toml")  # UTF-8, but a control character
    assert message(nul).startswith(f"stage file {str(nul)!r}: not valid TOML (")
    assert "\n" not in message(garbage)


# ------------------------------------------------------------------ mismatch draws
def test_draw_mismatch_is_deterministic_and_within_bounds_for_200_seeds() -> None:
    nominal = BoardConfig()
    x = 0.25
    seen = {key: [] for key in MISMATCH_KEYS}  # type: dict[str, list[float]]
    for seed in range(200):
        cfg = draw_mismatch(x, seed)
        assert cfg == draw_mismatch(x, seed)
        for key in MISMATCH_KEYS:
            ratio = getattr(cfg, key) / getattr(nominal, key)
            assert 1.0 - x <= ratio <= 1.0 + x, (seed, key)
            seen[key].append(ratio)
        # everything else is the base's
        assert replace(cfg, **{k: getattr(nominal, k) for k in MISMATCH_KEYS}) == nominal
    for key, ratios in seen.items():  # uniform on [0.75, 1.25]: it fills the interval
        assert min(ratios) < 0.76 and max(ratios) > 1.24, key
        assert np.mean(ratios) == pytest.approx(1.0, abs=0.03), key
    assert draw_mismatch(x, 1) != draw_mismatch(x, 2)
    # friction variation: the nominal 10 % times (1 +- x)
    assert 0.075 <= draw_mismatch(x, 7).friction_variation <= 0.125


def test_draw_mismatch_around_a_base_and_its_limits() -> None:
    base = replace(BoardConfig(), u0_v=20.0, plant_gain_scale=2.0, noise_rms_m=0.0)
    cfg = draw_mismatch(0.1, 5, base)
    assert 18.0 <= cfg.u0_v <= 22.0 and 1.8 <= cfg.plant_gain_scale <= 2.2 and cfg.noise_rms_m == 0.0
    assert draw_mismatch(0.0, 5, base) == base
    for seed in range(50):  # the widest mismatch still makes valid stages around nominal
        draw_mismatch(0.9, seed)
    for bad in (-0.1, 0.95, math.nan, True):
        with pytest.raises(ValueError, match="outside \\[0, 0.9\\]"):
            draw_mismatch(bad, 0)
    with pytest.raises(ValueError, match="seed"):
        draw_mismatch(0.1, -1)


# ------------------------------------------------------------------ sim move
def _sim_move(capsys: pytest.CaptureFixture[str], *extra: str) -> tuple[int, str]:
    from host.cli import main

    code = main(["sim", "move", "--target", "20um", "--json", *extra])
    return code, capsys.readouterr().out


def test_sim_move_with_mismatch_reports_the_drawn_stage_and_is_deterministic(
    capsys: pytest.CaptureFixture[str],
) -> None:
    code, out = _sim_move(capsys, "--mismatch", "0.25", "--seed", "3")
    assert code == 0
    again = _sim_move(capsys, "--mismatch", "0.25", "--seed", "3")
    assert again == (0, out)  # the same JSON, byte for byte
    data = json.loads(out)
    drawn = draw_mismatch(0.25, 3)
    assert data["config"]["stage"] == {key: getattr(drawn, key) for key in MISMATCH_KEYS}
    assert data["config"]["stage"]["plant_gain_scale"] == pytest.approx(1.1506, abs=1e-4)  # seed 3's draw
    (r,) = data["targets"]
    assert r["reached"] and abs(r["final_error_nm"]) <= 2.5
    # another seed draws another stage; no mismatch reports the nominal one
    other = json.loads(_sim_move(capsys, "--mismatch", "0.25", "--seed", "4")[1])
    assert other["config"]["stage"] != data["config"]["stage"]
    nominal = json.loads(_sim_move(capsys, "--seed", "3")[1])
    assert nominal["config"]["stage"] == {key: getattr(BoardConfig(), key) for key in MISMATCH_KEYS}


def test_sim_move_with_a_stage_file_and_a_mismatch_around_it(
    tmp_path: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    path = _write(tmp_path, "[board]\nalpha_m_per_v = 1.3e-9\nplant_gain_scale = 1.2\n")
    code, out = _sim_move(capsys, "--stage", str(path))
    assert code == 0
    stage = json.loads(out)["config"]["stage"]
    assert (stage["alpha_m_per_v"], stage["plant_gain_scale"], stage["u0_v"]) == (1.3e-9, 1.2, 35.0)
    code, out = _sim_move(capsys, "--stage", str(path), "--mismatch", "0.1", "--seed", "9")
    assert code == 0
    drawn = draw_mismatch(0.1, 9, load_stage(path))
    assert json.loads(out)["config"]["stage"]["alpha_m_per_v"] == drawn.alpha_m_per_v
    assert 1.17e-9 <= drawn.alpha_m_per_v <= 1.43e-9


def test_sim_move_refuses_a_bad_stage_or_mismatch_in_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str],
) -> None:
    from host.cli import main

    assert main(["sim", "move", "--target", "100nm", "--stage", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert err == f"stickslip: error: --stage: stage file {str(tmp_path)!r}: is a directory, not a TOML file\n"
    assert main(["sim", "move", "--target", "100nm", "--mismatch", "1.5"]) == 2
    assert capsys.readouterr().err == "stickslip: error: --mismatch: mismatch 1.5 outside [0, 0.9]\n"


# ------------------------------------------------------------------ the same [board] table in --config
def test_stack_config_accepts_the_stage_table(tmp_path: Path) -> None:
    from host.config import ConfigError, load_config

    f = tmp_path / "stack.toml"
    f.write_text("[board]\nseed = 3\nalpha_m_per_v = 1.8e-9\nu0_v = 30\nplant_gain_scale = 1.2\n"
                 "[board.physics]\nnoise_rms_m = 2e-9\n")
    cfg = load_config(f).board_config()
    assert (cfg.alpha_m_per_v, cfg.u0_v, cfg.plant_gain_scale, cfg.noise_rms_m) == (1.8e-9, 30.0, 1.2, 2e-9)
    assert cfg == load_stage(_write(tmp_path, "[board]\nalpha_m_per_v = 1.8e-9\nu0_v = 30\n"
                                    "plant_gain_scale = 1.2\nnoise_rms_m = 2e-9\n"))
    f.write_text("[board]\nu0_v = 30\n[board.physics]\nu0_v = 31\n")
    with pytest.raises(ConfigError, match=r"board.u0_v is given in \[board\] and in \[board.physics\]"):
        load_config(f)
    f.write_text("[board]\nplant_gain_scale = 50\n")
    with pytest.raises(ConfigError, match="plant_gain_scale"):
        load_config(f)
    with pytest.raises(ConfigError, match="is a directory"):
        load_config(tmp_path)
    f.write_bytes(b"\xff\xfe\x00\x01")
    with pytest.raises(ConfigError, match="not a TOML text file"):
        load_config(f)
