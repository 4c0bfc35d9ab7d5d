"""Trainee metrics and the task protocol on synthetic traces whose answers are known."""

from __future__ import annotations

import math

import numpy as np
import pytest

from sinusim.controller.assessment.protocol import TaskParams, TaskPhase, TaskProtocol
from sinusim.controller.assessment.trainee import compute_trainee_metrics, windowed_rates_mm_s
from tests.trial_traces import RATE_HZ, SURFACE_M, textbook_trial

RATE = RATE_HZ


def metrics(trace: dict, task: TaskParams | None = None):
    return compute_trainee_metrics(**trace, surface_position_m=SURFACE_M, task=task)


def test_every_metric_of_a_textbook_trial():
    m = metrics(textbook_trial())
    assert m.status == "complete" and m.released and m.end_reason == "released"
    assert m.peak_force_n == pytest.approx(6.5)
    assert m.fracture_force_n == pytest.approx(6.0)
    assert m.overshoot_n == pytest.approx(0.5)
    assert m.plunge_depth_mm == pytest.approx(4.0)
    assert m.reaction_time_s == pytest.approx(0.25)
    assert m.indentation_rate_mm_s == pytest.approx(2.0)
    assert m.indentation_rate_cv == pytest.approx(0.0, abs=1e-9)
    # Below the surface from the first sample after t = 1 s (1.005 s) to done (4.75 s), which holds for 0 s.
    assert m.time_in_contact_s == pytest.approx(4.75 - 1.005)
    assert m.time_to_fracture_s == pytest.approx(4.0 - 1.005)
    d = m.to_dict()
    assert d["status"] == "complete" and d["phases"][0] == {"phase": "ready", "t_s": 0.0}


def test_protocol_phases_of_a_textbook_trial():
    marks = metrics(textbook_trial()).phases
    got = [(mk.phase.value, mk.t_s) for mk in marks]
    assert [p for p, _ in got] == ["ready", "approach", "contact", "loading", "fracture", "stop", "done"]
    times = dict(got)
    assert times["approach"] == pytest.approx(0.02, abs=0.006)  # 0.2 mm at 10 mm/s (+ one tick of rounding)
    assert times["contact"] == pytest.approx(1.005)
    assert times["loading"] == pytest.approx(1.25)  # 0.5 mm deep at 2 mm/s
    assert times["fracture"] == 4.0
    assert times["stop"] == 4.25
    assert times["done"] == pytest.approx(4.75)  # released for release_hold_s = 0.5 s


def test_indentation_rate_mean_and_cv_of_an_uneven_push():
    """1 and 3 mm/s alternating every 0.5 s: mean 2 mm/s, 100 ms rates of 1 and 3, CV = 1/2."""
    t = np.round(np.arange(0, 4.0 + 1e-9, 1 / 1000.0), 9)
    seg = (np.floor(t / 0.5).astype(int) % 2 == 0)
    v = np.where(seg, 1.0, 3.0)
    x_mm = -5.0 + 1e-6 + np.concatenate([[0.0], np.cumsum(v[:-1]) / 1000.0])
    trace = dict(t=t, position_m=x_mm / 1000.0, force_n=np.full_like(t, 2.0), phase=["loading"] * t.size)
    m = metrics(trace)
    assert m.status == "no_fracture"
    assert m.indentation_rate_mm_s == pytest.approx(2.0, rel=1e-3)
    assert m.indentation_rate_cv == pytest.approx(0.5, rel=1e-2)
    rates = windowed_rates_mm_s(t, x_mm / 1000.0)
    assert rates.size == 40 and set(np.round(rates, 6)) == {1.0, 3.0}


def test_a_trial_without_contact_is_marked_and_not_scored():
    t = np.arange(400) / RATE
    trace = dict(t=t, position_m=np.full_like(t, -0.015), force_n=np.full_like(t, 0.2), phase=["no_contact"] * t.size)
    m = metrics(trace)
    assert m.status == "no_contact" and not m.released
    assert m.time_in_contact_s == 0.0 and m.peak_force_n == pytest.approx(0.2)
    for key in ("fracture_force_n", "overshoot_n", "plunge_depth_mm", "reaction_time_s", "indentation_rate_mm_s",
                "indentation_rate_cv", "time_to_fracture_s"):
        assert math.isnan(getattr(m, key)), key
        assert m.to_dict()[key] is None
    assert [mk.phase for mk in m.phases] == [TaskPhase.READY]


def test_a_trial_without_fracture_keeps_its_loading_metrics_only():
    tr = textbook_trial()
    keep = tr["t"] < 3.0
    trace = {k: (np.asarray(v)[keep] if k != "phase" else [p for p, kp in zip(v, keep) if kp]) for k, v in tr.items()}
    m = metrics(trace)
    assert m.status == "no_fracture"
    assert m.indentation_rate_mm_s == pytest.approx(2.0)
    assert m.time_in_contact_s == pytest.approx(2.995 - 1.005)
    assert math.isnan(m.plunge_depth_mm) and math.isnan(m.reaction_time_s) and math.isnan(m.time_to_fracture_s)


def test_no_release_leaves_the_reaction_time_undefined():
    tr = textbook_trial()
    tr["force_n"] = np.where(tr["t"] >= 4.0, 6.0, tr["force_n"])
    tr["position_m"] = np.where(tr["t"] >= 4.0, 0.001 + 0.02 * (tr["t"] - 4.0), tr["position_m"])
    m = metrics(tr)
    assert m.status == "complete" and not m.released and m.end_reason == ""
    assert math.isnan(m.reaction_time_s)
    assert m.plunge_depth_mm == pytest.approx(40.0)  # 20 mm/s for the 2 s to the end
    assert m.overshoot_n == 0.0


def test_a_retraction_ends_the_trial_as_retracted():
    tr = textbook_trial()
    t = tr["t"]
    tr["force_n"] = np.where(t >= 4.25, 1.0, tr["force_n"])  # still leaning on the tool ...
    tr["position_m"] = np.where(t >= 4.3, 0.005 - 0.01 * (t - 4.3), tr["position_m"])  # ... but pulling back 10 mm/s
    m = metrics(tr)
    assert m.end_reason == "retracted"
    assert m.reaction_time_s == pytest.approx(0.4, abs=0.006)  # 1 mm back from the deepest point at 4.4 s


def test_timeout_and_auto_end_off():
    proto = TaskProtocol(TaskParams(timeout_s=2.0), surface_position_m=SURFACE_M)
    steps = [proto.step(k / RATE, -0.015, 0.0, "no_contact") for k in range(int(2.5 * RATE))]
    assert proto.done and proto.end_reason == "timeout"
    assert steps[int(2.0 * RATE)].changed and steps[int(2.0 * RATE)].phase is TaskPhase.DONE
    manual = TaskProtocol(TaskParams(timeout_s=2.0, auto_end=False), surface_position_m=SURFACE_M)
    for k in range(int(2.5 * RATE)):
        manual.step(k / RATE, -0.015, 0.0, "no_contact")
    assert not manual.done


def test_pushing_again_after_a_release_returns_to_the_fracture_phase():
    proto = TaskProtocol(TaskParams(release_hold_s=1.0), surface_position_m=SURFACE_M)
    proto.step(0.0, 0.001, 6.0, "fractured")
    assert proto.step(0.1, 0.002, 0.1, "fractured").phase is TaskPhase.STOP
    assert proto.step(0.2, 0.003, 4.0, "fractured").phase is TaskPhase.FRACTURE
    assert proto.release_t_s == 0.1  # the reaction time counts to the first release
    assert proto.step(0.3, 0.004, 0.0, "fractured").plunge_mm == pytest.approx(3.0)


def test_bad_input():
    with pytest.raises(ValueError, match="equally long"):
        compute_trainee_metrics(t=[0, 1], position_m=[0], force_n=[0, 0], phase=["no_contact"] * 2,
                                surface_position_m=SURFACE_M)
    with pytest.raises(ValueError, match="no samples"):
        compute_trainee_metrics(t=[], position_m=[], force_n=[], phase=[], surface_position_m=SURFACE_M)
    with pytest.raises(ValueError, match="surface_position_m"):
        TaskProtocol(surface_position_m=math.nan)
    proto = TaskProtocol(surface_position_m=SURFACE_M)
    proto.step(0.0, -0.015, 0.0, "no_contact")
    assert proto.step(math.nan, math.nan, math.inf, "no_contact").phase is TaskPhase.READY  # held, not raised


def test_a_stale_spell_is_missing_data_not_a_release():
    """A stale sensor is recorded as no reading (NaN here): not 0 N, which would end the trial as released."""
    trace = textbook_trial()
    t = np.asarray(trace["t"])
    f = np.asarray(trace["force_n"], dtype=float).copy()
    spell = (t >= 2.0) & (t < 2.6)  # loading, longer than the release hold
    f[spell] = np.nan
    m = metrics({**trace, "force_n": f})
    assert m.status == "complete" and m.end_reason == "released"
    assert m.fracture_force_n == pytest.approx(6.0) and m.peak_force_n == pytest.approx(6.5)
    at_fracture = np.asarray(trace["force_n"], dtype=float).copy()
    at_fracture[(t >= 3.99) & (t <= 4.01)] = np.nan
    unknown = metrics({**trace, "force_n": at_fracture})
    assert math.isnan(unknown.fracture_force_n) and math.isnan(unknown.overshoot_n)  # unknown, not 0
    assert unknown.to_dict()["overshoot_n"] is None
