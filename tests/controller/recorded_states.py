"""Closed-loop states recorded from a randomised operator, for the solver-agreement tests."""

from __future__ import annotations

from functools import cache
from typing import Any

import numpy as np

from sinusim.controller.params import ControllerParams, ObserverParams, RigParams
from sinusim.controller.simulation.closed_loop import simulate
from sinusim.controller.simulation.operators import draw_population, operator_profile
from sinusim.controller.stack import StackDesign, design_stack


#: The observer the states were recorded with (the request before the 0.945 default), so that this regression guard
#: keeps its states whatever the tuning. It is not the acceptance of "the IPM equals the reference on every state":
#: at the 0.945 default the sampled run passes a plunge state (call 815, gamma 6.6e6) where the moves differ by
#: 3.8e-3 N with the reference's cost bound 4.5e-7 relative lower, and 7 of the run's 1112 calls differ by more
#: than 1e-4 N from the reference without equilibration (on all 7 the IPM's bound is the higher one: the IPM breaks
#: down there). docs/BENCHMARKS.md (item 3) has the whole run.
RECORDED_OBSERVER = ObserverParams(disturbance_decay_rate=0.95)


@cache
def recorded_run(controller: str, model: str, formulation: str, *,
                 observer: ObserverParams = RECORDED_OBSERVER) -> tuple[StackDesign, tuple[tuple[Any, ...], ...]]:
    """Every controller call of a closed-loop run of the first operator of population (10, 2) who keeps pushing
    after the fracture (the plunge, the travel stop, saturated first moves), as (xi, region, kwargs)."""
    op = next(o for o in draw_population(10, 2) if "keeps-pushing" in o.tags)
    prof = operator_profile(op)
    cp = ControllerParams(name=controller, model=model, formulation=formulation)  # type: ignore[arg-type]
    design = design_stack(RigParams(controller=cp, observer=observer), offline=True)
    calls: list[tuple[Any, ...]] = []
    step = design.controller.step

    def spy(xi: np.ndarray, region: int, **kw: Any) -> Any:
        calls.append((xi.copy(), region, {k: (v.copy() if isinstance(v, np.ndarray) else v) for k, v in kw.items()}))
        return step(xi, region, **kw)

    design.controller.step = spy  # type: ignore[method-assign]
    simulate(prof.force_at, prof.duration_s, params=op.rig_params(controller=cp), design=design, seed=op.seed)
    design.controller.step = step  # type: ignore[method-assign]
    return design, tuple(calls)


def hard_and_sampled(calls: tuple[tuple[Any, ...], ...], *, every: int, hardest: int) -> list[int]:
    """Every ``every``-th call plus the ``hardest`` with the largest feed-forward |offset| (the plunge)."""
    off = np.array([abs(kw["u_offset_n"]) for _, _, kw in calls])
    return sorted(set(range(0, len(calls), every)) | set(np.argsort(-off)[:hardest].tolist()))
