"""True plant, load cell and closed loop: signs, energy, switching, rate limits."""

import math

import numpy as np
import pytest

from sinusim.controller.models.plant import ArmParams
from sinusim.controller.params import ControllerParams, OperatorParams, RigParams
from sinusim.controller.simulation.closed_loop import LoadCell, TruePlant, simulate
from sinusim.controller.simulation.profiles import load_profile


def test_plant_at_rest_stays_at_rest():
    p = TruePlant(ArmParams(), substep_s=5e-4)
    p.reset(-0.015)
    for _ in range(2000):
        p.substep(0.0)
    assert p.position_m == pytest.approx(-0.015, abs=1e-15) and p.velocity_m_s == 0.0


def test_positive_force_moves_the_tool_forward():
    p = TruePlant(ArmParams(), substep_s=5e-4)
    p.reset(0.0)
    for _ in range(200):
        p.substep(1.0)
    assert p.velocity_m_s > 0 and p.position_m > 0
    q = TruePlant(ArmParams(), substep_s=5e-4)
    q.reset(0.0)
    for _ in range(200):
        q.substep(-1.0)
    assert q.position_m == pytest.approx(-p.position_m, rel=1e-12)


def test_unforced_plant_is_dissipative():
    p = TruePlant(ArmParams(), substep_s=5e-4)
    p.reset(0.0)
    p.x[:2] = [0.05, 0.05]  # device and hand moving at 50 mm/s
    speeds = []
    for _ in range(4000):
        p.substep(0.0)
        speeds.append(abs(p.x[0]) + abs(p.x[1]))
    assert speeds[-1] < 1e-3 * speeds[0]
    # The device velocity decays exactly like exp(-a t) of eq (3) while no force acts on it.
    assert p.x[0] == pytest.approx(0.05 * math.exp(-22.0 * 2.0), rel=1e-6)


def test_plant_switches_region_on_the_true_position():
    p = TruePlant(ArmParams(), substep_s=5e-4)
    p.reset(-0.0101)
    assert p.region() == 0
    p.x[3] = 0.0
    assert p.region() == 1
    p.x[3] = 0.0101
    assert p.region() == 2


def test_load_cell_holds_between_samples_and_quantises():
    cell = LoadCell(OperatorParams(sensor_rate_hz=100.0, sensor_noise_n=0.0, sensor_quantum_n=0.05))
    readings = [cell.read(k * 0.001, 1.234 + k * 0.001) for k in range(50)]
    changes = sum(1 for a, b in zip(readings, readings[1:]) if a != b)
    assert changes <= 5  # 100 Hz over 50 ms: at most 5 new samples
    assert all(abs(r / 0.05 - round(r / 0.05)) < 1e-9 for r in readings)


@pytest.mark.parametrize("model", ["derived", "paper"])
def test_short_closed_loop_run_tracks_and_stays_finite(model):
    prof = load_profile("fast")
    params = RigParams(controller=ControllerParams(name="pd", model=model))
    res = simulate(prof.force_at, 4.0, params=params)
    assert np.all(np.isfinite(res.position_m)) and np.all(np.isfinite(res.u_n))
    assert np.all(np.abs(res.u_n) <= params.controller.u_max_n + 1e-12)
    err = res.position_m - res.reference_m
    assert np.sqrt(np.mean(err**2)) < 1e-3
    assert {0, 1} <= set(res.region.tolist())  # crosses the -10 mm boundary on the way in


def test_recorded_reference_is_the_virtual_tool_at_the_sample_time():
    """Each record pairs y(t_k) with r(t_k): the tick's reference is where the tool was when the position was
    sampled, not the next tick's target (a one-tick lag of ~0.5 mm in the plunge at 200 Hz)."""
    from sinusim.controller.models.virtual_env import VirtualEnvironment

    prof = load_profile("fast")
    params = RigParams(controller=ControllerParams(name="pd", model="derived"))
    res = simulate(prof.force_at, 2.0, params=params)
    start = params.operator.start_position_m
    venv = VirtualEnvironment(params.virtual_tool, params.tissue, start_m=start)
    cell = LoadCell(params.operator, seed=0)
    expected = []
    for t in res.t:
        expected.append(venv.r)
        venv.step(cell.read(float(t), prof.force_at(float(t))), 1.0 / res.rate_hz)
    assert res.reference_m[0] == start
    np.testing.assert_allclose(res.reference_m, expected, rtol=0, atol=1e-12)
    assert np.ptp(res.reference_m) > 1e-3  # the tool moved, so a one-tick shift would fail the comparison


def test_paper_plant_reproduces_eqs_35_to_37_at_5ms():
    from sinusim.controller.models.plant import paper_model_set

    ms = paper_model_set()
    p = TruePlant(ArmParams(), substep_s=0.005, model="paper")
    p.reset(0.0)
    p.substep(1.0)
    # One 5 ms step from rest under 1 N: the velocity states follow B_2 of eq (36).
    assert p.x[:3] == pytest.approx(ms.regions[1].B[:, 0], rel=1e-6)
    with pytest.raises(ValueError, match="unknown plant"):
        TruePlant(ArmParams(), substep_s=0.005, model="matlab")


def test_a_profile_plays_from_its_first_row(tmp_path):
    """A trace cut out of a longer recording (first t = 5 s) plays as the same operator, not 5 s late and cut short."""
    from sinusim.controller.simulation.profiles import save_profile

    fast = load_profile("fast")
    shifted = type(fast)("shifted", fast.t + 5.0, fast.force_n)
    path = tmp_path / "shifted.csv"
    save_profile(shifted, path)
    again = load_profile(path)
    assert again.t[0] == 0.0 and again.duration_s == pytest.approx(fast.duration_s, abs=1e-3)
    probe = np.linspace(0.0, fast.duration_s, 97)
    np.testing.assert_allclose([again.force_at(t) for t in probe], [fast.force_at(t) for t in probe], atol=1e-4)


def test_a_profile_cell_with_an_underscore_is_not_a_number(tmp_path):
    """Python's float reads "1_0" as 10; a CSV cell like that is a typo, and a 10x force on the hand."""
    from sinusim.controller.simulation.profiles import ProfileError

    path = tmp_path / "typo.csv"
    path.write_text("t,force\n0,0\n0.5,1_0\n1,0\n", encoding="utf-8")
    with pytest.raises(ProfileError, match="line 3: expected numbers"):
        load_profile(path)
