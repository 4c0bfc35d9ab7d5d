"""Haptic-interface and human-arm models, and the piecewise-linear plant builder.

* Haptic interface, eq (3): x'' + a_i x' = b_i F in three regions split at
  +/-10 mm (SI units: x in m, F in N).
* Human arm, Table 3 and eq (33)/(34): the five-parameter model
  x_h / x_d = (b1 s + k1) / (m s^2 + (b1 + b2) s + k1 + k2), with the
  "k_h1 + h_h2" typo read as k1 + k2.
* Plant per region, eq (34): v_h / F = b_i / (s + a_i) * arm(s), a 3-state
  model in velocity form, discretised by zero-order hold at Ts.

Two model sets are offered: ``paper`` (eqs 35-37 verbatim, Ts = 5 ms) and
``derived`` (built here from eq 3, eq 34 and Table 3). Both report their
region boundaries and ``region_of(y)``, which maps a measured position to
its region index (0 = most negative).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike, NDArray
from pydantic import BaseModel, ConfigDict, Field, model_validator

from sinusim.controller import paper
from sinusim.controller.schema_ui import ui
from sinusim.controller.validation import finite_matrix, positive

ModelName = Literal["paper", "derived"]
#: The five arm parameters of Table 3, in the order (m, k1, k2, b1, b2) used by every array of them.
ARM_FIELDS: tuple[str, ...] = ("mass_kg", "k1_n_per_m", "k2_n_per_m", "b1_n_s_per_m", "b2_n_s_per_m")


class ArmParams(BaseModel):
    """Five-parameter human-arm model (Table 3), SI units."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    mass_kg: float = Field(paper.ARM_MASS_KG, gt=0, le=20, title="Arm mass", description="Arm mass m_h [kg] (Table 3).",
                           json_schema_extra=ui(order=1, unit="kg", source="Table 3"))
    k1_n_per_m: float = Field(paper.ARM_K1_N_PER_M, gt=0, le=1e5, title="Grip stiffness",
                              description="Grip stiffness k_h1 [N/m] (Table 3).",
                              json_schema_extra=ui(order=2, unit="N/m", source="Table 3"))
    k2_n_per_m: float = Field(paper.ARM_K2_N_PER_M, gt=0, le=1e5, title="Arm stiffness",
                              description="Arm stiffness k_h2 [N/m] (Table 3).",
                              json_schema_extra=ui(order=3, unit="N/m", source="Table 3"))
    b1_n_s_per_m: float = Field(paper.ARM_B1_N_S_PER_M, gt=0, le=1e4, title="Grip damping",
                                description="Grip damping b_h1 [N s/m] (Table 3).",
                                json_schema_extra=ui(order=4, unit="N s/m", source="Table 3"))
    b2_n_s_per_m: float = Field(paper.ARM_B2_N_S_PER_M, gt=0, le=1e4, title="Arm damping",
                                description="Arm damping b_h2 [N s/m] (Table 3).",
                                json_schema_extra=ui(order=5, unit="N s/m", source="Table 3"))

    def scaled(self, factors: tuple[float, float, float, float, float]) -> "ArmParams":
        """An arm that differs from this one: (m, k1, k2, b1, b2) multiplied by ``factors``.

        A common factor on all five leaves eq (33) unchanged (only ratios enter
        it), so differing arms need differing factors.
        """
        if len(factors) != 5:
            raise ValueError(f"factors must have 5 entries (m, k1, k2, b1, b2), got {len(factors)}")
        for i, f in enumerate(factors):
            positive(f"factors[{i}]", f)
        return ArmParams.from_values(self.values() * np.asarray(factors, dtype=float))

    def values(self) -> NDArray[np.float64]:
        """(m, k1, k2, b1, b2) as an array, in ``ARM_FIELDS`` order."""
        return np.array([getattr(self, n) for n in ARM_FIELDS])

    @classmethod
    def from_values(cls, values: ArrayLike) -> "ArmParams":
        """The arm with (m, k1, k2, b1, b2) = ``values`` (validated)."""
        v = np.asarray(values, dtype=float).ravel()
        if v.shape != (5,):
            raise ValueError(f"arm values must have 5 entries (m, k1, k2, b1, b2), got shape {v.shape}")
        return cls(**{n: float(x) for n, x in zip(ARM_FIELDS, v)})


class DeviceParams(BaseModel):
    """Piecewise-linear haptic-interface model of eq (3), SI units."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    damping_per_s: tuple[float, float, float] = Field(
        paper.DEVICE_DAMPING_PER_S, description="a_i per region, most negative first [1/s] (eq 3)."
    )
    gain_per_kg: tuple[float, float, float] = Field(
        paper.DEVICE_GAIN_PER_KG, description="b_i per region, most negative first [1/kg] (eq 3)."
    )
    region_bounds_m: tuple[float, float] = Field(
        paper.REGION_BOUNDS_M, description="Boundaries between the three regions [m] (eq 3)."
    )

    @model_validator(mode="after")
    def _check(self) -> "DeviceParams":
        for name in ("damping_per_s", "gain_per_kg"):
            for i, value in enumerate(getattr(self, name)):
                if value <= 0:
                    raise ValueError(f"{name}[{i}] must be > 0, got {value}")
        lo, hi = self.region_bounds_m
        if not lo < hi:
            raise ValueError(f"region_bounds_m must be increasing, got {self.region_bounds_m}")
        return self


@dataclass(frozen=True)
class StateSpace:
    """A linear model x' = A x + B u (or x+ = A x + B u), y = C x.

    Parameters
    ----------
    A, B, C : ndarray
        State (n x n), input (n x m) and output (p x n) matrices.
    ts : float or None
        Sample time [s] for a discrete model, ``None`` for continuous.
    """

    A: NDArray[np.float64]
    B: NDArray[np.float64]
    C: NDArray[np.float64]
    ts: float | None = None

    def __post_init__(self) -> None:
        a = finite_matrix("A", self.A)
        n = a.shape[0]
        if a.shape != (n, n):
            raise ValueError(f"A must be square, got shape {a.shape}")
        b = finite_matrix("B", self.B, shape=(n, None))
        c = finite_matrix("C", self.C, shape=(None, n))
        if self.ts is not None:
            positive("ts", self.ts)
        for name, value in (("A", a), ("B", b), ("C", c)):
            value.setflags(write=False)
            object.__setattr__(self, name, value)

    @property
    def n_states(self) -> int:
        return self.A.shape[0]

    @property
    def is_discrete(self) -> bool:
        return self.ts is not None

    def poles(self) -> NDArray[np.complex128]:
        """Eigenvalues of A."""
        return np.linalg.eigvals(self.A)

    def is_controllable(self, *, tol: float = 1e-9) -> bool:
        """Rank test on the scaled controllability matrix."""
        return _full_rank(_krylov(self.A, self.B), self.n_states, tol)

    def is_observable(self, *, tol: float = 1e-9) -> bool:
        """Rank test on the scaled observability matrix."""
        return _full_rank(_krylov(self.A.T, self.C.T), self.n_states, tol)

    def dc_gain(self) -> NDArray[np.float64]:
        """Steady-state gain C (I - A)^-1 B (discrete) or -C A^-1 B (continuous)."""
        n = self.n_states
        m = np.eye(n) - self.A if self.is_discrete else -self.A
        return self.C @ np.linalg.solve(m, self.B)


def _krylov(a: NDArray[np.float64], b: NDArray[np.float64]) -> NDArray[np.float64]:
    cols = [b]
    for _ in range(a.shape[0] - 1):
        cols.append(a @ cols[-1])
    return np.hstack(cols)


def _full_rank(m: NDArray[np.float64], n: int, tol: float) -> bool:
    s = np.linalg.svd(m / max(np.abs(m).max(), 1e-300), compute_uv=False)
    return bool(s[-1] > tol * s[0]) if len(s) >= n else False


def arm_filter(arm: ArmParams) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Numerator and denominator of x_h/x_d = (b1 s + k1)/(m s^2 + (b1+b2) s + k1+k2), eq (33)."""
    num = np.array([arm.b1_n_s_per_m, arm.k1_n_per_m])
    den = np.array([arm.mass_kg, arm.b1_n_s_per_m + arm.b2_n_s_per_m, arm.k1_n_per_m + arm.k2_n_per_m])
    return num, den


def continuous_region_model(a_per_s: float, b_per_kg: float, arm: ArmParams) -> StateSpace:
    """Continuous eq (34) for one region, in physical coordinates.

    States: device velocity v_d [m/s], hand velocity v_h [m/s], and the
    spring force on the hand w = (k1 + k2) x_h - k1 x_d [N]. Input: force on
    the device [N]. Output: v_h [m/s].
    """
    a = positive("a_per_s", a_per_s)
    b = positive("b_per_kg", b_per_kg)
    m, k1, k2 = arm.mass_kg, arm.k1_n_per_m, arm.k2_n_per_m
    b1, b2 = arm.b1_n_s_per_m, arm.b2_n_s_per_m
    A = np.array(
        [
            [-a, 0.0, 0.0],
            [b1 / m, -(b1 + b2) / m, -1.0 / m],
            [-k1, k1 + k2, 0.0],
        ]
    )
    return StateSpace(A, np.array([[b], [0.0], [0.0]]), np.array([[0.0, 1.0, 0.0]]))


def zoh(sys: StateSpace, ts: float) -> StateSpace:
    """Zero-order-hold discretisation of a continuous model at ``ts`` [s]."""
    if sys.is_discrete:
        raise ValueError("zoh needs a continuous model; this one has ts set")
    ts = positive("ts", ts)
    n, m = sys.B.shape
    block = np.zeros((n + m, n + m))
    block[:n, :n] = sys.A
    block[:n, n:] = sys.B
    e = scipy.linalg.expm(block * ts)
    return StateSpace(e[:n, :n], e[:n, n:], sys.C, ts)


def continuous_from_discrete(sys: StateSpace) -> StateSpace:
    """Inverse of ``zoh`` by the matrix logarithm (for resampling the paper's set)."""
    if not sys.is_discrete:
        raise ValueError("continuous_from_discrete needs a discrete model")
    n, m = sys.B.shape
    block = np.eye(n + m)
    block[:n, :n] = sys.A
    block[:n, n:] = sys.B
    log = scipy.linalg.logm(block)
    if np.max(np.abs(log.imag)) > 1e-9:
        raise ValueError("A has eigenvalues on the negative real axis: no real continuous equivalent")
    log = log.real / sys.ts
    return StateSpace(log[:n, :n], log[:n, n:], sys.C)


@dataclass(frozen=True)
class ModelSet:
    """Three region models of the LPV polytope, their boundaries and p(y).

    Parameters
    ----------
    name : {"paper", "derived"}
        Where the matrices come from.
    regions : tuple of StateSpace
        Discrete models, most negative region first.
    region_bounds_m : tuple of float
        Increasing boundaries between consecutive regions [m].
    continuous : tuple of StateSpace or None
        The continuous models the discrete ones were made from, if any.
    """

    name: str
    regions: tuple[StateSpace, ...]
    region_bounds_m: tuple[float, ...]
    continuous: tuple[StateSpace, ...] | None = field(default=None)

    def __post_init__(self) -> None:
        if len(self.regions) != len(self.region_bounds_m) + 1:
            raise ValueError(
                f"{len(self.regions)} regions need {len(self.regions) - 1} boundaries, "
                f"got {len(self.region_bounds_m)}"
            )
        bounds = np.asarray(self.region_bounds_m, dtype=float)
        if not np.all(np.isfinite(bounds)) or np.any(np.diff(bounds) <= 0):
            raise ValueError(f"region_bounds_m must be finite and strictly increasing (no gap or overlap), got {self.region_bounds_m}")
        ts = {r.ts for r in self.regions}
        if len(ts) != 1 or None in ts:
            raise ValueError(f"every region must be discrete with one sample time, got {ts}")
        shapes = {(r.A.shape, r.B.shape, r.C.shape) for r in self.regions}
        if len(shapes) != 1:
            raise ValueError(f"every region must have the same dimensions, got {shapes}")

    @property
    def ts(self) -> float:
        """Sample time [s]."""
        return float(self.regions[0].ts)  # type: ignore[arg-type]

    @property
    def n_states(self) -> int:
        return self.regions[0].n_states

    def region_of(self, position_m: ArrayLike) -> NDArray[np.int64] | int:
        """p(y): region index of a measured position [m] (boundaries belong to the middle, eq 3)."""
        y = np.asarray(position_m, dtype=float)
        bounds = self.region_bounds_m
        # eq (3): -10 mm <= x <= 10 mm is the middle region, so the lowest
        # boundary belongs to the region above it and the others to the one below.
        idx = (y >= bounds[0]).astype(np.int64)
        for b in bounds[1:]:
            idx = idx + (y > b)
        return int(idx) if idx.ndim == 0 else idx.astype(np.int64)


def paper_model_set(*, ts: float = paper.SAMPLE_TIME_S) -> ModelSet:
    """Eqs (35)-(37) verbatim at Ts = 5 ms; at another ``ts`` resampled through the matrix log."""
    ts = positive("ts", ts)
    base = tuple(
        StateSpace(np.array(a), np.array(b).reshape(3, 1), np.array(c).reshape(1, 3), paper.SAMPLE_TIME_S)
        for a, b, c in zip(paper.PAPER_A, paper.PAPER_B, paper.PAPER_C)
    )
    if abs(ts - paper.SAMPLE_TIME_S) < 1e-15:
        return ModelSet("paper", base, paper.REGION_BOUNDS_M)
    cont = tuple(continuous_from_discrete(r) for r in base)
    return ModelSet("paper", tuple(zoh(c, ts) for c in cont), paper.REGION_BOUNDS_M, cont)


def derived_model_set(
    *, ts: float = paper.SAMPLE_TIME_S, arm: ArmParams | None = None, device: DeviceParams | None = None
) -> ModelSet:
    """Build eq (34) per region from eq (3) and Table 3, discretised by ZOH at ``ts`` [s]."""
    arm = arm if arm is not None else ArmParams()
    device = device if device is not None else DeviceParams()
    cont = tuple(
        continuous_region_model(a, b, arm) for a, b in zip(device.damping_per_s, device.gain_per_kg)
    )
    return ModelSet("derived", tuple(zoh(c, ts) for c in cont), device.region_bounds_m, cont)


def model_set(name: str, *, ts: float = paper.SAMPLE_TIME_S, arm: ArmParams | None = None) -> ModelSet:
    """The model set called ``name`` ("paper" or "derived")."""
    if name == "paper":
        return paper_model_set(ts=ts)
    if name == "derived":
        return derived_model_set(ts=ts, arm=arm)
    raise ValueError(f"unknown model set {name!r}: expected 'paper' or 'derived'")
