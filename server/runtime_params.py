"""Parameter changes and controller re-designs on the running rig (mixed into ``Runtime``).

Parameter changes arrive validated. Live groups (tissue, operator,
virtual_tool, task) are applied in the loop thread at the next step
boundary; redesign groups (controller, observer) run ``design_stack`` in a
background thread and are swapped in at a step boundary only on success,
the newest request superseding older ones. Each applied change is an
event of the running trial.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import logging
import threading
import time
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, TypeVar

import numpy as np
from pydantic import BaseModel

from sinusim.controller.assessment.protocol import expected_orbit_m
from sinusim.controller.models.plant import ArmParams
from sinusim.controller.params import REDESIGN_GROUPS, RigParams
from sinusim.controller.simulation.closed_loop import simulate
from sinusim.controller.stack import ControlStack, StackDesign, design_stack
from sinusim.devices.sim import SimRig
from sinusim.server.runtime_types import ActiveTrial, ConflictError, RedesignStatus, RuntimeConfig
from sinusim.server.schemas import TrialDesign

log = logging.getLogger(__name__)
T = TypeVar("T")

#: A new design first runs this many ticks in simulation (a steady push), each ``ControlStack.step`` timed on
#: this machine; the first STEP_TEST_WARMUP (cold starts, caches) are not judged.
STEP_TEST_TICKS, STEP_TEST_WARMUP = 30, 5
STEP_TEST_PUSH_N = 3.0
#: The share of the tick its median step may take: beyond it the loop misses most deadlines, the watchdog trips
#: after 20 in a row and the force is held at zero, so such a design is refused before it goes online.
STEP_TEST_SHARE = 0.8
#: On the rig an MPC solve stops at this share of the tick and the step takes the fallback move (for the
#: offset-free formulation the closed-form qmm-du-rt move of the current state): a late move is a deadline miss,
#: which the hand feels as a held force. The rest of the tick (observer, device, virtual tool, the other threads'
#: GIL) reached a p99 of 2.6 ms at 200 Hz on a slow host with qmm-du-rt. There qmm-du-ipm on the `fast` profile
#: missed 7.8 % of a trial's ticks at 0.6, 1.2 % at 0.4, with a quarter of its moves the fallback's at the same
#: RMSD (docs/BENCHMARKS.md).
RIG_SOLVE_SHARE = 0.4
#: The share of the test steps that may fall back: beyond it the design would run as its fallback law on the rig.
STEP_TEST_FALLBACK_SHARE = 0.2


def design_for_rig(params: RigParams, rate_hz: float) -> StackDesign:
    """``design_stack`` for the ``rate_hz`` loop, its solves cut at ``RIG_SOLVE_SHARE`` of the tick, then timed by
    ``check_step_time`` on this machine (ValueError, naming the figures, if it cannot keep the ticks)."""
    design = design_stack(params, rate_hz=rate_hz, solve_budget_s=RIG_SOLVE_SHARE / rate_hz)
    check_step_time(design, rate_hz)
    return design


def check_step_time(design: StackDesign, rate_hz: float) -> None:
    """ValueError, naming the figures and the way out, if ``design`` cannot keep the ``rate_hz`` loop's ticks."""
    run = simulate(lambda _t: STEP_TEST_PUSH_N, STEP_TEST_TICKS * design.ts, params=design.params, design=design)
    judged = STEP_TEST_TICKS - STEP_TEST_WARMUP
    median_ms = float(np.median(run.step_ms[STEP_TEST_WARMUP:]))
    fallbacks = sum(1 for s in run.status[STEP_TEST_WARMUP:] if s.startswith("fallback"))
    tick_ms = 1e3 / rate_hz
    name = design.params.controller.name
    if rate_hz > 200:
        way_out = "Choose qmm-du-rt or pd, or serve at --rate 200."
    elif name == "qmm-du-ipm":
        way_out = "Choose qmm-du-rt (the same LMIs, its tail fixed offline) or pd, or serve at a lower --rate."
    else:
        way_out = "Choose qmm-du-ipm (the same MPC with its own solver), qmm-du-rt or pd."
    budget = f"{RIG_SOLVE_SHARE * tick_ms:.2g} ms"
    if median_ms > STEP_TEST_SHARE * tick_ms:
        cut = f", though {fallbacks} of its solves were cut at {budget}" if fallbacks else ""
        raise ValueError(
            f"{name} takes {median_ms:.1f} ms a step on this machine (median of {judged} test steps{cut}), too long "
            f"for the {tick_ms:g} ms tick of the {rate_hz:g} Hz loop: the force would be held at zero. " + way_out)
    if fallbacks > STEP_TEST_FALLBACK_SHARE * judged:
        raise ValueError(
            f"{name} does not finish its solve within {budget} (its share of the {tick_ms:g} ms tick of the "
            f"{rate_hz:g} Hz loop) on this machine: {fallbacks} of {judged} test steps fell back to another law, so "
            f"the rig would not run {name}. " + way_out)


class RuntimeParams:
    """The parameter side of ``Runtime``: the state below is owned and initialised by ``Runtime``."""

    config: RuntimeConfig
    rig: SimRig | None
    redesign: RedesignStatus
    _params: RigParams
    _params_lock: threading.Lock
    _redesign_pool: concurrent.futures.ThreadPoolExecutor
    _redesign_gen: int
    _redesign_target: RigParams | None
    _orbit_m: float
    _trial: ActiveTrial | None
    _tick_t_s: float

    if TYPE_CHECKING:  # defined by Runtime (the loop thread's side)
        def _call_in_loop(self, fn: Callable[[], T], *, timeout_s: float = 2.0) -> T: ...

        def _require_stack(self) -> ControlStack: ...

        def _event(self, kind: str, detail: str) -> None: ...

    def apply_arm(self, arm: ArmParams, *, source: str) -> str:
        """Design for ``arm`` in this thread (raises ValueError unless certified), then swap it in."""
        with self._params_lock:
            base = self._redesign_target if self._redesign_target is not None else self._params
            # Validated, unlike model_copy(update=...): nothing out of its limits reaches the params or the store.
            controller = type(base.controller).model_validate(
                {**base.controller.model_dump(), "arm": arm.model_dump(), "arm_source": source})
            target = base.model_copy(update={"controller": controller})
            self._redesign_gen += 1  # supersedes a background redesign; target carries its changes
            self._redesign_target = None
        t0 = time.perf_counter()
        design = design_for_rig(target, self.config.rate_hz)
        design_s = time.perf_counter() - t0
        self._call_in_loop(lambda: self._swap(design, design_s))
        self.redesign = RedesignStatus("done", 1.0, "", f"{target.controller.name} designed in {design_s:.2f} s")
        radii = ", ".join(f"{r:.3f}" for r in design.observer.spectral_radius_per_region)
        gain = ", its least-H2 gain" if design.observer.objective == "h2" else ""
        return (f"applied: observer certified at rho {design.observer.rho:.4f} per tick{gain} (spectral radii {radii}), "
                f"{target.controller.name} designed in {design_s:.2f} s")

    # -- parameters -------------------------------------------------------------------
    def update_group(self, group: str, value: BaseModel) -> str:
        """Apply one validated group: ``"now"`` (at the next step), ``"redesigning"``, or ``"next_trial"``
        (the task, while a trial runs: that trial keeps the task it started with)."""
        with self._params_lock:
            if group in REDESIGN_GROUPS:
                base = self._redesign_target if self._redesign_target is not None else self._params
                if getattr(base, group) == value:  # nothing to redesign (a form sent back unchanged)
                    return "redesigning" if self._redesign_target is not None else "now"
                self._start_redesign(base.model_copy(update={group: value}))
                return "redesigning"
            self._call_in_loop(lambda: self._apply_live(group, value))
            return "next_trial" if group == "task" and self.active_trial_id is not None else "now"

    def apply_params(self, params: RigParams) -> str:
        """Apply every group that differs from the current ones (e.g. a preset)."""
        redesign = False
        for group in type(params).model_fields:
            value = getattr(params, group)
            target = self._redesign_target if group in REDESIGN_GROUPS and self._redesign_target else self._params
            if getattr(target, group) != value:
                redesign = self.update_group(group, value) == "redesigning" or redesign
        return "redesigning" if redesign else "now"

    def _apply_live(self, group: str, value: Any) -> None:
        stack = self._require_stack()
        if group == "tissue":
            stack.venv.tissue.set_params(value)
            self._orbit_m = expected_orbit_m(value)
        elif group == "virtual_tool":
            stack.venv.tool = value
        elif group == "operator" and self.rig is not None:
            self.rig.set_params(value)
        elif group not in ("operator", "task"):  # the task applies from the next trial start
            raise ValueError(f"unknown live parameter group {group!r}")
        self._params = self._params.model_copy(update={group: value})
        # Keep the design's copy current, so that a later swap_design does not revert this change.
        stack.design = dataclasses.replace(stack.design, params=self._params)
        self._event("params", f"{group}: {value.model_dump_json()}")

    def _start_redesign(self, target: RigParams) -> None:
        self._redesign_gen += 1
        self._redesign_target = target
        self.redesign = RedesignStatus("running", 0.0, "")
        self._redesign_pool.submit(self._redesign, self._redesign_gen, target)

    def _redesign(self, gen: int, target: RigParams) -> None:
        if gen != self._redesign_gen:
            return  # superseded by a newer request
        self.redesign = RedesignStatus("running", 0.1, "")
        t0 = time.perf_counter()
        try:
            design = design_for_rig(target, self.config.rate_hz)
        except Exception as exc:  # noqa: BLE001 - any design failure keeps the old design
            if gen == self._redesign_gen:
                self._redesign_target = None
                # A ValueError is a design's own refusal, written for people; anything else is named by its type.
                text = str(exc) if isinstance(exc, ValueError) else f"{type(exc).__name__}: {exc}"
                self.redesign = RedesignStatus("failed", 1.0, text[:500])
                self._event("redesign_failed", f"{exc}; kept controller {self._params.controller.name}")
                log.warning("redesign failed, old design kept: %s", exc)
            return
        if gen != self._redesign_gen:
            return
        self.redesign = RedesignStatus("running", 0.9, "")
        try:
            self._call_in_loop(lambda: self._swap(design, time.perf_counter() - t0))
        except (ConflictError, TimeoutError) as exc:
            self.redesign = RedesignStatus("failed", 1.0, f"swap failed: {exc}")
            return
        if gen == self._redesign_gen:
            self._redesign_target = None
            self.redesign = RedesignStatus("done", 1.0, "", f"{target.controller.name} designed in "
                                                            f"{time.perf_counter() - t0:.2f} s")

    def _swap(self, design: StackDesign, design_s: float) -> None:
        stack = self._require_stack()
        params = self._params.model_copy(
            update={"controller": design.params.controller, "observer": design.params.observer})
        stack.swap_design(dataclasses.replace(design, params=params))
        self._params = params
        if (trial := self._trial) is not None:
            trial.designs.append(TrialDesign(self._tick_t_s - trial.t0_s, params.controller.u_max_n, params.controller.name))
        self._event("params", f"redesigned in {design_s:.2f} s: controller {params.controller.model_dump_json()}, "
                              f"observer {params.observer.model_dump_json()}")
