"""Admittance virtual environment: the measured force drives a virtual tool.

The virtual tool is a mass and a damper pushed by the measured operator
force against the tissue law:

    m_v r'' = F_measured - b_v r' - F_tissue(r, r').

Its position r is the reference the device must track (Fig. 5). When the
tissue fractures, F_tissue falls along the cutting slope a(v) < 0 and the
tool plunges, as the real one does. In the cut, F_2 acts as a resistance
(it opposes advance and holds a tool at rest, but does not push it back).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from pydantic import BaseModel, ConfigDict, Field

from sinusim.controller.models.tissue import TissueModel, TissueParams, TissuePhase
from sinusim.controller.schema_ui import ui

#: The travel stop as a stiff spring-damper [N/m] (critically damped with the tool's mass): a velocity
#: reset to 0 at the stop was a step in r' that no controller can follow (docs/CONTROLLER.md 9.5).
TRAVEL_STOP_STIFFNESS_N_PER_M = 5000.0


class VirtualToolParams(BaseModel):
    """The virtual endoscopic tool rendered by the admittance loop."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    mass_kg: float = Field(0.5, gt=0.01, le=10, title="Tool mass",
                           description="Mass m_v of the virtual tool: heavier feels more sluggish [kg].",
                           json_schema_extra=ui(order=1, unit="kg"))
    damping_n_s_per_m: float = Field(60.0, gt=0.1, le=1000, title="Tool damping",
                                     description="Damping b_v of the virtual tool: higher feels like moving "
                                                 "through honey [N s/m].",
                                     json_schema_extra=ui(order=2, unit="N s/m"))
    substep_s: float = Field(2.5e-4, gt=1e-6, le=1e-3, title="Integration step",
                             description="Integration step of the virtual tool [s].",
                             json_schema_extra=ui(order=10, level="expert", unit="s", display_unit="ms",
                                                  display_factor=1e3))
    travel_limit_m: float = Field(0.05, gt=0.001, le=0.2, title="Travel limit",
                                  description="The tool meets a stiff spring-damper stop at +/- this position [m].",
                                  json_schema_extra=ui(order=11, level="expert", unit="m", display_unit="mm",
                                                       display_factor=1e3))


@dataclass(frozen=True)
class VirtualEnvState:
    """Reference and tissue state after one update."""

    reference_m: float
    reference_velocity_m_s: float
    tissue_force_n: float
    phase: TissuePhase
    fracture_just_happened: bool


class VirtualEnvironment:
    """Integrates the virtual tool against the tissue (semi-implicit Euler substeps)."""

    def __init__(self, tool: VirtualToolParams | None = None, tissue: TissueParams | None = None,
                 *, start_m: float = 0.0) -> None:
        self.tool = tool if tool is not None else VirtualToolParams()
        self.tissue = TissueModel(tissue)
        self.reset(start_m)

    def reset(self, start_m: float = 0.0) -> None:
        """Tool at rest at ``start_m`` [m], tissue intact."""
        self.r = float(start_m)
        self.r_dot = 0.0
        self.tissue.reset()
        self.tissue_force_n = 0.0

    def step(self, force_n: float, dt: float) -> VirtualEnvState:
        """Advance by ``dt`` [s] under the measured force ``force_n`` [N] (held)."""
        f_in = force_n if math.isfinite(force_n) else 0.0
        m, b = self.tool.mass_kg, self.tool.damping_n_s_per_m
        lim = self.tool.travel_limit_m
        steps = max(1, int(math.ceil(dt / self.tool.substep_s - 1e-9)))
        h = dt / steps
        fractured_now = False
        for _ in range(steps):
            ts = self.tissue.step(self.r, self.r_dot, h)
            fractured_now = fractured_now or ts.fracture_just_happened
            f_t = ts.force_n
            if ts.phase is TissuePhase.FRACTURED and self.r_dot <= 0.0:
                # Cutting resistance is dissipative: it holds a tool that is not
                # advancing (up to F_2) but never pushes it back out of the cut.
                f_t = min(max(f_in, 0.0), f_t)
            self.tissue_force_n = f_t
            # Past the travel limit a spring-damper pushes back (implicit in its damper, like b_v).
            over = abs(self.r) - lim
            f_stop = -math.copysign(TRAVEL_STOP_STIFFNESS_N_PER_M * over, self.r) if over > 0 else 0.0
            c_stop = 2.0 * math.sqrt(TRAVEL_STOP_STIFFNESS_N_PER_M * m) if over > 0 else 0.0
            # Implicit in the damper so that large b_v stays stable at any h.
            self.r_dot = (self.r_dot + h * (f_in - f_t + f_stop) / m) / (1.0 + h * (b + c_stop) / m)
            self.r += h * self.r_dot
        return VirtualEnvState(self.r, self.r_dot, self.tissue_force_n, self.tissue.phase, fractured_now)
