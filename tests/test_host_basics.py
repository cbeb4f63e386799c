"""Units, the config file and the open-loop CLI: values in, numbers out, one-line errors."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from host.cli import main
from host.config import ConfigError, load_config, parse_config
from host.units import UnitError, parse_quantity


@pytest.mark.parametrize(("text", "dim", "value"), [
    ("100nm", "length", 100e-9), ("1.5um", "length", 1.5e-6), ("2mm", "length", 2e-3),
    ("-0.5mm", "length", -0.5e-3), ("80V", "voltage", 80.0), ("1kHz", "frequency", 1e3),
    ("20ms", "time", 20e-3), ("50us", "time", 50e-6), ("1e6", "rate", 1e6), ("1V/us", "rate", 1e6),
    ("3", "length", 3.0), ("1.24 nm", "length", 1.24e-9),
])
def test_parse_quantity(text: str, dim: str, value: float) -> None:
    assert parse_quantity(text, dim) == pytest.approx(value, rel=1e-12)


@pytest.mark.parametrize(("text", "dim"), [("100nV", "length"), ("abc", "voltage"), ("1e999V", "voltage"),
                                            ("5 parsecs", "length"), ("", "time")])
def test_parse_quantity_refuses(text: str, dim: str) -> None:
    with pytest.raises(UnitError, match="--x"):
        parse_quantity(text, dim, name="--x")


def test_config_file_round_trip_and_refusals(tmp_path: Path) -> None:
    good = tmp_path / "good.toml"
    good.write_text('[firmware]\ntick_hz = 2000\n[firmware.params]\n"fine.kp" = 2e8\n'
                    '"ontarget.window" = "5nm"\n"coarse.law" = "bc"\n[board.physics]\nnoise_rms_m = 0.0\n')
    cfg = load_config(good)
    assert cfg.firmware_tick_hz == 2000.0
    assert cfg.firmware_params == {"fine.kp": 2e8, "ontarget.window": pytest.approx(5e-9), "coarse.law": 1.0}
    assert cfg.board_config().noise_rms_m == 0.0
    for doc, key in [({"firmwar": {}}, "'firmwar'"), ({"firmware": {"params": {"fine.kq": 1}}}, "fine.kq"),
                     ({"firmware": {"params": {"fine.kp": -1.0}}}, "fine.kp"),
                     ({"firmware": {"params": {"info.tick_hz": 5.0}}}, "read-only"),
                     ({"board": {"physics": {"noise": 1.0}}}, "board.physics.'noise'"),
                     ({"board": {"physics": {"noise_rms_m": 1.0}}}, "noise_rms_m"),
                     ({"firmware": {"tick_hz": 1e7}}, "firmware.tick_hz"),
                     ({"board": {"seed": -1}}, "board.seed")]:
        with pytest.raises(ConfigError, match=key):
            parse_config(doc)
    with pytest.raises(ConfigError, match="not found"):
        load_config(tmp_path / "missing.toml")


def test_sim_sawtooth_json_fields(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "sawtooth", "--amplitude", "150V", "--frequency", "500Hz", "--duration", "20ms",
                 "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["periods"] == 10
    assert data["step_nm"] == pytest.approx(180.0, rel=0.1)
    assert data["displacement_nm"] == pytest.approx(1800.0, rel=0.1)
    assert data["slip_events"] == 10 and data["max_abs_voltage_v"] == pytest.approx(150.0)


def test_sim_negative_amplitude_steps_backwards(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "sawtooth", "--amplitude", "-75V", "--frequency", "2kHz", "--duration", "50ms",
                 "--seed", "3", "--json"]) == 0
    data = json.loads(capsys.readouterr().out)
    assert data["periods"] == 100
    assert data["step_nm"] == pytest.approx(-62.6, rel=0.05)


def test_sim_ramp_and_vstep_cli(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "ramp", "--to", "100V", "--rate", "1e6", "--json"]) == 0
    ramp = json.loads(capsys.readouterr().out)
    assert ramp["slip_events"] == 0 and ramp["max_abs_voltage_v"] == pytest.approx(100.0, abs=0.01)
    assert main(["sim", "vstep", "--to", "38V", "--json"]) == 0
    step = json.loads(capsys.readouterr().out)
    assert step["slip_events"] == 1 and step["displacement_nm"] < 0.947 * 38


def test_sim_table_output_is_readable(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "vstep", "--to", "38V"]) == 0
    out = capsys.readouterr().out
    assert "slip events" in out and "1" in out


@pytest.mark.parametrize("argv", [
    ["sim", "sawtooth", "--amplitude", "150Q", "--frequency", "500Hz", "--duration", "20ms"],
    ["sim", "sawtooth", "--amplitude", "150V", "--frequency", "-5Hz", "--duration", "20ms"],
    ["sim", "sawtooth", "--amplitude", "150V", "--frequency", "500Hz", "--duration", "20V"],
    ["sim", "ramp", "--to", "100V", "--rate", "0"],
    ["sim", "vstep", "--to", "38V", "--noise-nm", "5V"],
    ["sim", "vstep", "--to", "38V", "--seed", "x"],
])
def test_bad_values_exit_2_with_one_line(argv: list[str]) -> None:
    proc = subprocess.run([sys.executable, "-m", "host.cli", *argv], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "error" in lines[0] and "Traceback" not in proc.stderr


def test_prefixes_are_case_sensitive_and_the_greek_mu_is_micro() -> None:
    """``1mHz`` was read as 1 MHz (issue 10): milli and mega differ only in case."""
    from host.units import UnitError, parse_quantity

    assert parse_quantity("1mHz", "frequency") == 1e-3
    assert parse_quantity("1MHz", "frequency") == 1e6
    assert parse_quantity("2khz", "frequency") == 2e3  # one unit spelled that way: accepted
    with pytest.raises(UnitError, match=r"'mhz' in '1mhz' is ambiguous: write MHz or mHz"):
        parse_quantity("1mhz", "frequency")
    assert parse_quantity("0.1\u03bcm", "length") == pytest.approx(1e-7)  # Greek mu, as typed
    assert parse_quantity("0.1\u00b5m", "length") == pytest.approx(1e-7)  # micro sign
    assert parse_quantity("80v", "voltage") == 80.0 and parse_quantity("5mV", "voltage") == 5e-3


def test_param_list_shows_a_value_and_its_range_in_the_same_unit() -> None:
    """`param list` once showed values in mm beside ranges in m."""
    from host.cli.params import _fmt_param, _fmt_range
    from protocol.params import PARAMS

    lengths = [p for p in PARAMS.values() if p.unit == "m"]
    assert len(lengths) >= 6
    for p in lengths:
        value, rng = _fmt_param(p, p.default), _fmt_range(p, p.default)
        assert value.split()[-1] == rng.split()[-1] in ("mm", "um", "nm"), (p.name, value, rng)
    assert _fmt_range(PARAMS[41], 0.1) == "[-200, 200] mm" and _fmt_param(PARAMS[41], 0.1) == "100 mm"
