"""Loss-side schedules: each kind against its formula, bounds, and the callback's per-step values."""

import math

import pytest

from aqf.errors import ConfigError
from aqf.train.schedules import LossSchedules, ScheduleConfig


@pytest.mark.parametrize("step", [0, 25, 50, 75, 100, 150])
def test_each_kind_equals_its_formula(step):
    a, b, T = 0.9, 0.2, 100
    p = min(step / T, 1.0)
    assert ScheduleConfig("constant", a).value(step, T) == a
    assert ScheduleConfig("linear", a, b).value(step, T) == pytest.approx(a + (b - a) * p)
    assert ScheduleConfig("cosine", a, b).value(step, T) == pytest.approx(
        b + (a - b) * 0.5 * (1 + math.cos(math.pi * p))
    )
    k = 10.0
    s = lambda x: 1 / (1 + math.exp(-x))  # noqa: E731
    want = a + (b - a) * (s(k * (p - 0.5)) - s(-k / 2)) / (s(k / 2) - s(-k / 2))
    assert ScheduleConfig("sigmoid", a, b, steepness=k).value(step, T) == pytest.approx(want)


def test_endpoints_midpoints_and_own_horizon():
    cos = ScheduleConfig("cosine", 1.0, 0.0)
    assert (
        cos.value(0, 10) == 1.0 and cos.value(10, 10) == pytest.approx(0.0) and cos.value(5, 10) == pytest.approx(0.5)
    )
    sig = ScheduleConfig("sigmoid", 0.0, 1.0)
    assert (
        sig.value(0, 8) == pytest.approx(0.0)
        and sig.value(4, 8) == pytest.approx(0.5)
        and sig.value(8, 8) == pytest.approx(1.0)
    )
    own = ScheduleConfig("linear", 0.0, 1.0, total_steps=4)
    assert own.value(2, 1000) == 0.5 and own.value(9, 1000) == 1.0  # its own horizon, then held


def test_values_leaving_their_bounds_are_refused():
    with pytest.raises(ConfigError, match=r"r_loss_weight.end = 1.2 leaves \[0, 1\]"):
        LossSchedules(r_loss_weight=ScheduleConfig("cosine", 0.9, 1.2))
    with pytest.raises(ConfigError, match="margin_weight.start"):
        LossSchedules(margin_weight=ScheduleConfig("linear", -0.1, 0.5))
    with pytest.raises(ConfigError, match="unknown schedule kind 'exp'"):
        ScheduleConfig("exp", 1.0)
    with pytest.raises(ConfigError, match="total_steps"):
        ScheduleConfig("linear", 0.0, 1.0, total_steps=0)


def test_values_cover_every_scheduled_quantity():
    s = LossSchedules(r_loss_weight=ScheduleConfig("cosine", 0.8, 0.2), margin=ScheduleConfig("linear", 1.0, 2.0))
    v = s.values(50, 100)
    assert set(v) == {"r_loss_weight", "format_weight", "start_weight", "end_weight", "margin_weight", "margin"}
    assert v["r_loss_weight"] == pytest.approx(0.5) and v["margin"] == pytest.approx(1.5)
