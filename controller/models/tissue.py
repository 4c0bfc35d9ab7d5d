"""Phenomenological sinus-tissue fracture model, eq (1)-(2) and Tables 1-2.

The law is written in the paper's units: indentation ``x`` in mm, indentation
rate ``v`` in mm/min and force in gram-force (see docs/REPRODUCTION.md for
this reading). ``TissueModel.force_n`` converts at the boundary, once, from
the tool position [m] and velocity [m/s] to newtons.

Phases: ``no_contact`` (tool above the surface), ``loading`` (F_1 of eq 2)
and ``fractured`` (latched; F_2 of eq 2 while the tool is past x_f). The
fracture displacement x_f(v) is evaluated at the indentation rate at the
moment of fracture and then frozen, together with F_f(v) and a(v).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator

from sinusim.controller import paper
from sinusim.controller.schema_ui import ui

MM_PER_M = 1000.0
GF_N = paper.GRAM_FORCE_N
S_PER_MIN = 60.0


class TissuePhase(str, enum.Enum):
    """Contact phase of the tool against the orbital floor."""

    NO_CONTACT = "no_contact"
    LOADING = "loading"
    FRACTURED = "fractured"


class TissueParams(BaseModel):
    """Every tunable number of the tissue law (defaults: Tables 1-2 and eq 2)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    static_force_coeffs_gf: tuple[float, float, float, float] = Field(
        paper.STATIC_FORCE_COEFFS_GF,
        title="Resistance with depth",
        description="How hard the orbital floor pushes back at each depth before it breaks: the static force "
                    "F_s(x) polynomial, highest power first [gf/mm^k] (Table 1).",
        json_schema_extra=ui(order=1, section="feel", unit="gf/mm^k", display_unit="N/mm^k", display_factor=GF_N,
                             source="Table 1", terms=("x³", "x²", "x", "constant"), preview=("x", "mm", (2, 5, 10))),
    )
    fracture_displacement_coeffs_mm: tuple[float, float, float] = Field(
        paper.FRACTURE_DISPLACEMENT_COEFFS_MM,
        title="Depth at which the floor breaks",
        description="Indentation at fracture as a function of the push speed: the x_f(v) polynomial, "
                    "highest power first [mm/(mm/min)^k] (eq 2).",
        json_schema_extra=ui(order=10, section="fracture", unit="mm/(mm/min)^k", source="eq 2",
                             terms=("v²", "v", "constant"), preview=("v", "mm/min", (30, 100, 300))),
    )
    fracture_force_coeffs_gf: tuple[float, float, float] = Field(
        paper.FRACTURE_FORCE_COEFFS_GF,
        title="Force at which the floor breaks",
        description="Fracture force as a function of the push speed: the F_f(v) polynomial, highest power first "
                    "[gf/(mm/min)^k] (Table 1).",
        json_schema_extra=ui(order=11, section="fracture", unit="gf/(mm/min)^k", display_unit="N/(mm/min)^k",
                             display_factor=GF_N, source="Table 1", terms=("v²", "v", "constant"),
                             preview=("v", "mm/min", (30, 100, 300))),
    )
    cutting_slope_coeffs_gf_per_mm: tuple[float, float, float, float, float] = Field(
        paper.CUTTING_SLOPE_COEFFS_GF_PER_MM,
        title="Give after the break",
        description="How fast the resistance falls per mm once the floor is broken (negative: it gives way): the "
                    "cutting slope a(v) polynomial, highest power first (Table 1). A positive slope is read as 0: "
                    "the cut never gets harder than the fracture force (Table 1's fit turns positive above "
                    "~505 mm/min) [gf/mm/(mm/min)^k].",
        json_schema_extra=ui(order=12, section="fracture", unit="gf/mm/(mm/min)^k", display_unit="N/mm/(mm/min)^k",
                             display_factor=GF_N, source="Table 1", terms=("v⁴", "v³", "v²", "v", "constant"),
                             preview=("v", "mm/min", (30, 100, 300))),
    )
    relaxation_k: float = Field(
        paper.RELAXATION_K, gt=0, le=1e4, title="Rate stiffness K",
        description="Stiffness of the speed-dependent part of the resistance; with B it sets the relaxation time "
                    "tau_s = B/K [gf/mm] (Table 2).",
        json_schema_extra=ui(order=2, section="feel", unit="gf/mm", display_unit="N/mm", display_factor=GF_N,
                             source="Table 2"),
    )
    relaxation_b: float = Field(
        paper.RELAXATION_B, gt=0, le=1e3, title="Rate damping B",
        description="How much a faster push adds to the resistance; with K it sets the relaxation time "
                    "tau_s = B/K, in minutes (Table 2) [gf min/mm].",
        json_schema_extra=ui(order=3, section="feel", unit="gf min/mm", display_unit="N min/mm", display_factor=GF_N,
                             source="Table 2"),
    )
    stiffness_mode: Literal["constant", "local"] = Field(
        "constant", title="Stiffness in the rate term",
        description="K(x) in eq (2): 'constant' uses K; 'local' uses the slope of the resistance curve dF_s/dx.",
        json_schema_extra=ui(order=20, level="expert"),
    )
    surface_position_mm: float = Field(
        -5.0, ge=-50, le=50, title="Tissue surface position",
        description="Where the orbital floor starts along the tool axis, in device coordinates (the tool rests at "
                    "-15 mm) [mm].",
        json_schema_extra=ui(order=4, section="feel", unit="mm"),
    )
    rate_min_mm_min: float = Field(
        10.0, gt=0, le=1e4, title="Slowest push speed modelled",
        description="Slower pushes are treated as this speed [mm/min].",
        json_schema_extra=ui(order=21, level="expert", unit="mm/min"),
    )
    rate_max_mm_min: float = Field(
        600.0, gt=0, le=1e4, title="Fastest push speed modelled",
        description="Faster pushes are treated as this speed [mm/min].",
        json_schema_extra=ui(order=22, level="expert", unit="mm/min"),
    )
    rate_filter_s: float = Field(
        0.2, ge=0, le=5, title="Push-speed smoothing",
        description="Time constant of the low-pass filter on the measured push speed [s].",
        json_schema_extra=ui(order=23, level="expert", unit="s"),
    )

    @model_validator(mode="after")
    def _rate_range(self) -> "TissueParams":
        if self.rate_min_mm_min >= self.rate_max_mm_min:
            raise ValueError(f"the slowest push speed modelled (rate_min_mm_min, {self.rate_min_mm_min:g} mm/min) "
                             f"must be below the fastest (rate_max_mm_min, {self.rate_max_mm_min:g} mm/min)")
        return self

    @property
    def tau_s(self) -> float:
        """Relaxation time constant tau_s = B/K [min] (Table 2)."""
        return self.relaxation_b / self.relaxation_k


# --- The law: pure, vectorised functions (x in mm, v in mm/min, force in gf) ---
# A Python float stays a float, with math's operations: the virtual tool steps the law 20 times a 5 ms rig tick,
# and numpy's set-up per call on a scalar was most of the tick (a step took ~60 us, now ~5 us). Anything else is a
# float array. The two give the same numbers (the same IEEE operations in the same order).

FloatOrArray = float | NDArray[np.float64]


def _arg(x: ArrayLike) -> FloatOrArray:
    return float(x) if isinstance(x, float) else np.asarray(x, dtype=float)  # np.float64 too: a float subclass


def _polyval(coeffs: tuple[float, ...], x: FloatOrArray) -> FloatOrArray:
    """``np.polyval``'s Horner sums."""
    out: FloatOrArray = 0.0 if isinstance(x, float) else np.zeros(np.shape(x))
    for c in coeffs:
        out = out * x + c
    return out


def _clip(x: FloatOrArray, lo: float, hi: float) -> FloatOrArray:
    return min(max(x, lo), hi) if isinstance(x, float) else np.minimum(np.maximum(x, lo), hi)


def _exp(x: FloatOrArray) -> FloatOrArray:
    return math.exp(x) if isinstance(x, float) else np.exp(x)


def _where(cond: bool | NDArray[np.bool_], a: FloatOrArray, b: float) -> FloatOrArray:
    return (a if cond else b) if isinstance(cond, bool) else np.where(cond, a, b)


def static_force_gf(x_mm: ArrayLike, params: TissueParams) -> FloatOrArray:
    """F_s(x) of Table 1 [gf] at indentation ``x_mm`` [mm]."""
    return _polyval(params.static_force_coeffs_gf, _arg(x_mm))


def static_stiffness_gf_per_mm(x_mm: ArrayLike, params: TissueParams) -> FloatOrArray:
    """dF_s/dx [gf/mm], the 'local' reading of K(x) in eq (2)."""
    return _polyval(tuple(np.polyder(params.static_force_coeffs_gf).tolist()), _arg(x_mm))


def fracture_displacement_mm(v_mm_min: ArrayLike, params: TissueParams) -> FloatOrArray:
    """x_f(v) of eq (2) [mm] at indentation rate ``v_mm_min`` [mm/min]."""
    return _polyval(params.fracture_displacement_coeffs_mm, _arg(v_mm_min))


def fracture_force_gf(v_mm_min: ArrayLike, params: TissueParams) -> FloatOrArray:
    """F_f(v) of Table 1 [gf]."""
    return _polyval(params.fracture_force_coeffs_gf, _arg(v_mm_min))


def cutting_slope_gf_per_mm(v_mm_min: ArrayLike, params: TissueParams) -> FloatOrArray:
    """a(v) of Table 1 [gf/mm]."""
    return _polyval(params.cutting_slope_coeffs_gf_per_mm, _arg(v_mm_min))


def clamp_rate(v_mm_min: ArrayLike, params: TissueParams) -> FloatOrArray:
    """The rate the law is evaluated at: the signed v clipped to the valid range [mm/min].

    The law (eq 2) is fitted to indentation at constant rates; a tool being withdrawn (v < 0) is read as the
    slowest modelled indentation. With |v|, a withdrawal counted as a fast push: it lowered x_f below the tool, so
    backing off broke the floor, and it added a fast push's rate term (about B v, up to 0.12 N) to the force
    pushing the tool out.
    """
    return _clip(_arg(v_mm_min), params.rate_min_mm_min, params.rate_max_mm_min)


def loading_force_gf(x_mm: ArrayLike, v_mm_min: ArrayLike, params: TissueParams) -> FloatOrArray:
    """F_1 of eq (2) [gf] for indentation ``x_mm`` > 0 [mm] at rate ``v_mm_min`` [mm/min].

    F_1 = F_s(x) + K(x) v tau_s (1 - exp(-x / (v tau_s))); zero for x <= 0.
    """
    x = _arg(x_mm)
    vt = clamp_rate(v_mm_min, params) * params.tau_s
    xp = _clip(x, 0.0, math.inf)
    k = params.relaxation_k if params.stiffness_mode == "constant" else static_stiffness_gf_per_mm(xp, params)
    f = static_force_gf(xp, params) + k * vt * (1.0 - _exp(-xp / vt))
    return _where(x > 0.0, f, 0.0)


def cutting_force_gf(
    x_mm: ArrayLike, fracture_rate_mm_min: float, fracture_x_mm: float, params: TissueParams
) -> FloatOrArray:
    """F_2 of eq (2) [gf]: F_f(v_f) + min(a(v_f), 0) (x - x_f), floored at 0, for x > x_f.

    Table 1's a(v) turns positive above ~505 mm/min (+14 N/mm at 600): read as printed, a fast push would meet
    a wall that stiffens after the fracture instead of the plunge. The cut is never stiffer than a flat F_f.
    """
    x = _arg(x_mm)
    slope = _clip(cutting_slope_gf_per_mm(fracture_rate_mm_min, params), -math.inf, 0.0)
    f = fracture_force_gf(fracture_rate_mm_min, params) + slope * (x - fracture_x_mm)
    return _where(x > fracture_x_mm, _clip(f, 0.0, math.inf), 0.0)


@dataclass(frozen=True)
class TissueState:
    """Result of one ``TissueModel.step``."""

    force_n: float
    phase: TissuePhase
    indentation_mm: float
    fracture_just_happened: bool


class TissueModel:
    """Stateful tissue: tracks the phase and latches the fracture.

    Parameters
    ----------
    params : TissueParams
        The law's parameters.

    Notes
    -----
    After fracture the tool meets only the cutting force F_2 past the
    latched x_f; pulled back inside the crack it meets none. ``reset()``
    gives an intact tissue again.
    """

    def __init__(self, params: TissueParams | None = None) -> None:
        self.params = params if params is not None else TissueParams()
        self.reset()

    def reset(self) -> None:
        """Intact tissue, no contact."""
        self.rate_mm_min = 0.0
        self.fractured = False
        self.fracture_rate_mm_min = float("nan")
        self.fracture_x_mm = float("nan")
        self.phase = TissuePhase.NO_CONTACT

    def set_params(self, params: TissueParams) -> None:
        """Swap parameters; a latched fracture stays latched."""
        self.params = params

    def indentation_mm(self, position_m: float) -> float:
        """Indentation below the surface [mm] of a tool at ``position_m`` [m]."""
        return position_m * MM_PER_M - self.params.surface_position_mm

    def step(self, position_m: float, velocity_m_s: float, dt_s: float) -> TissueState:
        """Advance by ``dt_s`` [s] for a tool at ``position_m`` [m] moving at ``velocity_m_s``.

        The indentation rate the law sees is ``velocity_m_s`` low-pass filtered
        with ``rate_filter_s``: sensor noise on the tool velocity must not
        move x_f(v). Returns the tissue reaction force [N] (>= 0).
        """
        p = self.params
        x = self.indentation_mm(position_m)
        v_now = velocity_m_s * MM_PER_M * S_PER_MIN
        alpha = 1.0 if p.rate_filter_s == 0 else dt_s / (p.rate_filter_s + dt_s)
        self.rate_mm_min += alpha * (v_now - self.rate_mm_min)
        v = self.rate_mm_min
        just = False
        if not self.fractured:
            if x <= 0.0:
                self.phase = TissuePhase.NO_CONTACT
                return TissueState(0.0, self.phase, x, False)
            rate = float(clamp_rate(v, p))
            if x >= float(fracture_displacement_mm(rate, p)):
                self.fractured = True
                self.fracture_rate_mm_min = rate
                self.fracture_x_mm = float(fracture_displacement_mm(rate, p))
                just = True
            else:
                self.phase = TissuePhase.LOADING
                return TissueState(float(loading_force_gf(x, v, p)) * paper.GRAM_FORCE_N, self.phase, x, False)
        self.phase = TissuePhase.FRACTURED
        f_gf = float(cutting_force_gf(x, self.fracture_rate_mm_min, self.fracture_x_mm, p))
        if just:
            # At the latch instant x >= x_f by at most one step: continue from F_f.
            f_gf = max(f_gf, float(fracture_force_gf(self.fracture_rate_mm_min, p)))
        return TissueState(f_gf * paper.GRAM_FORCE_N, self.phase, x, just)
