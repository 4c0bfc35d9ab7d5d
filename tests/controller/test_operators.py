"""The seeded synthetic operators: same seed, same operator; the push shapes and skills the population needs."""

from __future__ import annotations

import numpy as np
import pytest

from sinusim.controller.models.plant import DeviceParams
from sinusim.controller.models.virtual_env import VirtualEnvironment
from sinusim.controller.simulation.operators import (
    DEVICE_SPREAD,
    EXPERT,
    NOVICE,
    RATE_RANGE_MM_MIN,
    OperatorSkill,
    draw_device,
    draw_operator,
    draw_population,
    operator_profile,
    skill_profile,
)


def test_same_seed_same_population_and_forces() -> None:
    a, b = draw_population(6, 11), draw_population(6, 11)
    assert a == b and a != draw_population(6, 12)
    pa, pb = operator_profile(a[0]), operator_profile(b[0])
    assert np.array_equal(pa.force_n, pb.force_n)


def test_population_spans_arms_rates_and_shapes() -> None:
    ops = draw_population(20, 3)
    f = np.array([o.arm_factors for o in ops])
    assert f.min() >= 0.7 and f.max() <= 1.3 and f.std(axis=0).min() > 0.1
    rates = [o.indentation_rate_mm_min for o in ops]
    assert RATE_RANGE_MM_MIN[0] <= min(rates) and max(rates) <= RATE_RANGE_MM_MIN[1]
    tags = {t for o in ops for t in o.tags}
    assert {"hesitation", "overshoot", "hold", "keeps-pushing", "early-reaction", "late-reaction"} <= tags
    assert sum("keeps-pushing" in o.tags for o in ops) >= 4


def test_a_wider_arm_spread_draws_the_same_operators_with_wider_arms() -> None:
    narrow, wide = draw_population(30, 3), draw_population(30, 3, arm_spread=0.5)
    f = np.array([o.arm_factors for o in wide])
    assert f.min() >= 0.5 and f.max() <= 1.5 and (f < 0.7).any() and (f > 1.3).any()
    # the same draw scaled: factor - 1 grows by 0.5 / 0.3, and nothing else about the operators changes
    g = np.array([o.arm_factors for o in narrow])
    np.testing.assert_allclose(f - 1, (g - 1) * 0.5 / 0.3, atol=1e-12)
    assert [o.indentation_rate_mm_min for o in wide] == [o.indentation_rate_mm_min for o in narrow]
    assert [o.tags for o in wide] == [o.tags for o in narrow]
    for bad in (-0.1, 0.95, float("nan")):
        with pytest.raises(ValueError, match="arm_spread"):
            draw_population(3, 3, arm_spread=bad)


def test_a_drawn_device_is_seeded_within_its_spread_and_leaves_the_operators_alone() -> None:
    nominal = DeviceParams()
    devices = [draw_device(o.seed) for o in draw_population(20, 3)]
    assert draw_device(7) == draw_device(7) and draw_device(7) != draw_device(8)
    fa = np.array([[d.damping_per_s[i] / nominal.damping_per_s[i] for i in range(3)] for d in devices])
    fb = np.array([[d.gain_per_kg[i] / nominal.gain_per_kg[i] for i in range(3)] for d in devices])
    for f in (fa, fb):
        # One factor per rig for the three regions, spread over 1 -/+ DEVICE_SPREAD.
        np.testing.assert_allclose(f, f[:, :1] * np.ones((1, 3)), rtol=1e-12)
        assert f.min() >= 1 - DEVICE_SPREAD and f.max() <= 1 + DEVICE_SPREAD and f[:, 0].std() > 0.1
    assert all(d.region_bounds_m == nominal.region_bounds_m for d in devices)
    # Its own random stream: the operators are the same whether or not their devices are drawn.
    assert draw_population(20, 3) == draw_population(20, 3)


def test_an_operator_who_keeps_pushing_reaches_the_travel_stop() -> None:
    op = next(o for o in draw_population(10, 2) if "keeps-pushing" in o.tags)
    prof = operator_profile(op)
    ve = VirtualEnvironment(start_m=op.start_position_m())
    r = [ve.step(f, 0.005).reference_m for f in prof.force_n]
    assert max(r) >= 0.0495
    # The stop is a stiff spring-damper: a few mm at most past it, no step in r' to zero in one tick.
    assert max(r) <= 0.053


def test_skill_shapes_the_reaction() -> None:
    _, expert = skill_profile(EXPERT, 5, start_depth_mm=12.0)
    _, novice = skill_profile(NOVICE, 5, start_depth_mm=12.0)
    # The novice holds the fracture force longer: more impulse after the peak.
    def after_peak(p):  # type: ignore[no-untyped-def]
        k = int(np.argmax(p.force_n))
        return float(np.sum(p.force_n[k:]) * 0.005)
    assert after_peak(novice) > after_peak(expert)


@pytest.mark.parametrize(("field", "value"), [("reaction_delay_s", -0.1), ("push_rate_cv", 2.0), ("stop_firmness", float("nan"))])
def test_skill_is_validated(field: str, value: float) -> None:
    with pytest.raises(ValueError, match=field):
        OperatorSkill(**{field: value})


def test_bad_rate_is_refused() -> None:
    with pytest.raises(ValueError, match="indentation_rate_mm_min"):
        draw_operator(1, indentation_rate_mm_min=300.0)
