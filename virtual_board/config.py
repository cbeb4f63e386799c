"""Every calibrated number of the virtual board, with its unit and where it comes from.

Chapter = Rakotondrabe, Haddab, Lutz, "Modeling and Control of Stick-slip
Micropositioning Devices" (shared/reference). "Ours" marks a value the chapter does not
give, chosen so that the chapter's measured behaviour is reproduced; the reasoning is
in the field's comment and in ``virtual_board/contact.py``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass, fields

__all__ = ["BoardConfig"]


@dataclass(frozen=True)
class BoardConfig:
    """Board parameters (SI units). Unknown keys are refused by :meth:`from_mapping`."""

    # --- step law (1.18), chapter §1.5.2 -------------------------------------------------
    alpha_m_per_v: float = 1.565e-9
    """alpha = 15.65e-7 mm/V: net step per volt of fast-edge swing above U0 (chapter)."""
    u0_v: float = 35.0
    """U0: dead zone of the step law; a fast edge of at most U0 gives no net step (chapter)."""

    # --- amplifier, SPEC §2.3 -------------------------------------------------------------
    v_limit_v: float = 150.0
    """Hard output clamp +-150 V (chapter: protects the actuators). Never exceeded."""
    slew_v_per_s: float = 2.5e7
    """Amplifier slew limit, 25 V/us (ours): 150 V in 6 us, the current limit of a piezo
    amplifier into the stage's capacitance. A bare jump arrives at this slope."""
    dac_bits: int = 16
    """DAC resolution over +-v_limit: 300 V / 65535 = 4.58 mV per LSB (ours)."""
    default_rise_fraction: float = 1.0
    """Sawtooth rise fraction when none is given (ours): 1.0 = the whole period rises
    except the fall, which then runs at the slew limit (6 us for 150 V). At 150 V and
    10 kHz the rise is then 150 V / 94 us = 1.6e6 V/s (SPEC §2.3). A smaller fraction
    slows the fall to (1 - R)/f, which no longer slips once slower than the stick limit."""
    safe_ramp_v_per_s: float = 1.0e6
    """Slope of the board's own ramps to 0 V (before a sawtooth starts from a DC level, on
    watchdog expiry, on stop): below the stick limit, so they never slip (ours)."""

    # --- stick / slip, SPEC §2.2 ----------------------------------------------------------
    stick_limit_v_per_s: float = 1.7e6
    """Stick limit (ours): an edge whose |dU/dt| stays at or below this never slips. Set so
    that the rise of a 150 V, 10 kHz sawtooth with rise fraction 0.9 (1.67e6 V/s) sticks,
    which is what Fig. 1.14b's agreement with (1.18) up to 10 kHz needs."""
    gross_slip_v_per_s: float = 3.4e6
    """Slope at which slip is complete (ours, 2 x stick limit). Between the two the
    contact is in the elastoplastic break-away region (chapter (1.3), Fig. 1.6): a fraction
    beta of the step-law slip happens, beta rising smoothly from 0 to 1."""
    contact_relax_s: float = 5e-6
    """Relaxation time of the contact (ours, s): a fast edge stays one edge across holds
    or slow pieces shorter than this, so a fast fall cut into short pieces slips like the
    same fall unbroken. 5 us is the contact's mechanical settling: the sub-step model's
    fast mode (1/194,086 rad/s = 5.2 us) and the period of its 203 kHz resonance (4.9 us).
    It is far above what a DAC or the segmenting of the waveform can insert into an edge
    (ns), and far below the rise of a 10 kHz sawtooth (94 us at the default rise
    fraction), so successive periods stay separate edges. 0 = every hold ends an edge.
    See ``virtual_board/contact.py``."""

    # --- friction map, SPEC §2.2 ----------------------------------------------------------
    friction_variation: float = 0.10
    """Peak relative variation of the step size along the travel, zero-mean (ours, from
    the chapter's 'the step is not very predictable'). 0 disables it."""
    friction_cell_m: float = 200e-9
    """Correlation length of the friction map: one random value per cell, linearly
    interpolated (ours: about one full step)."""

    # --- stage mismatch, SPEC §3.3 ("the stage it drives may differ") ---------------------
    plant_gain_scale: float = 1.0
    """Multiplies the sub-step model's static gain x_sub/U (dimensionless, [0.1, 10]; 1 =
    the chapter's 0.947 nm/V): a stage whose piezo deflects more or less per volt."""
    plant_pole_scale: float = 1.0
    """Multiplies the magnitude of every pole of the sub-step model (dimensionless,
    [0.1, 10]; 1 = the chapter's): a stiffer (> 1) or softer (< 1) stage, time constants
    divided by it, damping ratios and static gain unchanged. Both ranges hold any draw of
    ``virtual_board.stage.draw_mismatch`` (+-90 %) around 1."""

    # --- interferometer, SPEC §2.4 --------------------------------------------------------
    count_m: float = 1.24e-9
    """Interferometer resolution: 1.24 nm per count (chapter)."""
    noise_rms_m: float = 1.0e-9
    """Additive Gaussian position noise, RMS (SPEC default 1 nm; 0 allowed)."""
    latency_s: float = 0.0
    """Sensor latency: a sample reports the position this long before its time stamp."""
    dropout_probability: float = 0.0
    """Probability a sample is invalid (repeats the last reading, valid = False)."""
    glitch_probability: float = 0.0
    """Probability a sample carries a spurious jump of +-glitch_m."""
    glitch_m: float = 100e-9
    """Size of an injected glitch."""

    # --- link watchdog, SPEC §2.5 ---------------------------------------------------------
    watchdog_timeout_s: float = 0.3
    """No valid command for this long: ramp to 0 V at safe_ramp_v_per_s and latch the
    WATCHDOG fault (0 disables; open-loop studies disable it). Longer than the firmware's
    own board-link timeout (0.2 s), so the firmware notices a dead link first; long
    enough that a loaded 2-core laptop's scheduling stalls do not trip it."""

    drive_lease_periods: int = 100
    """A sawtooth drive is a lease (SPEC §2.5): once this many periods have run since the last
    DRIVE_DC, DRIVE_SAWTOOTH or DRIVE_STOP, the board ends the sawtooth itself: output to
    0 V at safe_ramp_v_per_s from wherever it is in the period (below the stick limit: no
    slip) and the LEASE fault latches until cleared. 100 (ours): at most 100 full steps,
    18 um, of blind travel after a firmware stops, at any frequency, while a firmware
    that refreshes every 1 ms can stall 10 ms at 10 kHz before it trips. Counted in periods,
    not time, because the travel is. A DC level is the watchdog's (it does not step).
    0 disables (open-loop studies)."""

    # --- reference mark and power-up position (virtual_board/index.py) ---------------------
    reference_mark_m: float = 0.0
    """Position of the reference mark on the stage (m, stage frame, [-0.1, 0.1]): where the
    index channel fires (virtual_board/index.py)."""
    powerup_m: float = 0.0
    """Centre of the power-up position (m, stage frame, [-0.1, 0.1]). The interferometer counts
    from where the stage was at power-up, so its zero is this plus a seeded draw."""
    powerup_span_m: float = 1e-3
    """Width of the seeded power-up draw (m, [0, 0.1]): the power-up position is uniform in
    powerup_m +- powerup_span_m / 2, one draw per board seed (ours: +-0.5 mm, a stage left
    anywhere near mid-travel). 0 = exactly powerup_m."""

    def __post_init__(self) -> None:
        checks: list[tuple[str, float, float, float]] = [
            ("alpha_m_per_v", self.alpha_m_per_v, 0.0, 1e-6),
            ("u0_v", self.u0_v, 0.0, 150.0),
            ("v_limit_v", self.v_limit_v, 1.0, 150.0),
            ("slew_v_per_s", self.slew_v_per_s, 1e5, 1e9),
            ("dac_bits", self.dac_bits, 8, 24),
            ("default_rise_fraction", self.default_rise_fraction, 0.0, 1.0),
            ("stick_limit_v_per_s", self.stick_limit_v_per_s, 1e3, 1e9),
            ("gross_slip_v_per_s", self.gross_slip_v_per_s, 1e3, 1e10),
            ("safe_ramp_v_per_s", self.safe_ramp_v_per_s, 1e2, 1e9),
            ("friction_variation", self.friction_variation, 0.0, 0.5),
            ("friction_cell_m", self.friction_cell_m, 1e-9, 1e-3),
            ("contact_relax_s", self.contact_relax_s, 0.0, 20e-6),
            ("plant_gain_scale", self.plant_gain_scale, 0.1, 10.0),
            ("plant_pole_scale", self.plant_pole_scale, 0.1, 10.0),
            ("count_m", self.count_m, 1e-12, 1e-6),
            ("noise_rms_m", self.noise_rms_m, 0.0, 1e-6),
            ("latency_s", self.latency_s, 0.0, 0.1),
            ("dropout_probability", self.dropout_probability, 0.0, 1.0),
            ("glitch_probability", self.glitch_probability, 0.0, 1.0),
            ("glitch_m", self.glitch_m, 0.0, 1e-3),
            ("watchdog_timeout_s", self.watchdog_timeout_s, 0.0, 60.0),
            ("drive_lease_periods", self.drive_lease_periods, 0, 1_000_000),
            ("reference_mark_m", self.reference_mark_m, -0.1, 0.1),
            ("powerup_m", self.powerup_m, -0.1, 0.1),
            ("powerup_span_m", self.powerup_span_m, 0.0, 0.1),
        ]
        for name, value, lo, hi in checks:
            if not (isinstance(value, int | float) and math.isfinite(value) and lo <= value <= hi):
                raise ValueError(f"board config {name}={value!r} outside [{lo:g}, {hi:g}]")
        # the orderings the physics relies on
        if not self.safe_ramp_v_per_s <= self.stick_limit_v_per_s <= self.slew_v_per_s:
            raise ValueError("board config needs safe_ramp_v_per_s <= stick_limit_v_per_s <= slew_v_per_s")
        if self.gross_slip_v_per_s <= self.stick_limit_v_per_s:
            raise ValueError("board config needs gross_slip_v_per_s > stick_limit_v_per_s")
        if int(self.dac_bits) != self.dac_bits:
            raise ValueError(f"board config dac_bits={self.dac_bits!r} must be an integer")

    @property
    def dac_lsb_v(self) -> float:
        """DAC step (V)."""
        return 2.0 * self.v_limit_v / (2 ** int(self.dac_bits) - 1)

    @classmethod
    def from_mapping(cls, values: Mapping[str, object]) -> BoardConfig:
        """Build from a mapping (a config file section); an unknown key is refused by name."""
        known = {f.name for f in fields(cls)}
        for key in values:
            if key not in known:
                raise ValueError(f"unknown board config key {key!r}")
        return cls(**values)  # type: ignore[arg-type]
