"""The supervisor's monitors: the rest-position estimator and the on-target detector."""

from __future__ import annotations

import random

from firmware_py.feedforward import SubStepModel
from firmware_py.monitors import OnTargetDetector, RestPositionEstimator


def test_estimator_integrates_the_model_over_linear_voltage_pieces() -> None:
    """``update`` is the model's ramp between samples (written out in the estimator for
    speed): the same numbers as ``SubStepModel.advance`` to the last bit."""
    model = SubStepModel(0.947e-9, 5_132.0)
    est = RestPositionEstimator(model)
    rng = random.Random(3)
    t, v = 0.0, 40.0
    assert est.update(t, v) == model.gain_m_per_v * v  # first sample: at rest
    x = est.x_sub_m
    for _ in range(500):
        t_new = t + rng.choice([0.0, 50e-6, 50e-6 * (1 + rng.random()), 500e-6])
        v_new = rng.uniform(-150.0, 150.0)
        dt = t_new - t
        if dt > 0.0:
            x, _ = model.advance(x, v, v_new, dt, dt)
        t = t_new
        assert est.update(t, v_new) == x
        assert est.rest_position(1e-6) == 1e-6 - x
        v = v_new


def test_on_target_detector_reports_whether_it_holds_history() -> None:
    od = OnTargetDetector(2.48e-9, 1e-3, 0.0)
    assert od.is_reset and not od.on_target
    od.update(0.0, 1e-9)
    assert not od.is_reset
    od.reset()
    assert od.is_reset and od.filtered_error_m == 0.0
    for k in range(30):
        on = od.update(k * 50e-6, 1e-9)
    assert on and not od.is_reset
