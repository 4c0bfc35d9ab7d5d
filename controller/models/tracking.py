"""Position-tracking model built from a model set, and steady-ramp targets.

Eq (34) is a velocity model (the paper removed the pole at the origin), but
Fig. 9 tracks displacement. We put the position back: each region's
continuous model gets the state p' = y (the hand/tool position of eq 33),
and the result is discretised by zero-order hold, so the measured output is
the position. The controller works in scaled units (mm, mm/s, N) so that
the weights of Section 4.2 act on numbers of order one.

Tracking is posed as regulation about the reference (Lu & Arkun 2000): for a
reference position r and rate r', the target state z_s(r, r') is the state
that moves at constant velocity r' through r, and F_s(r') the device force
that keeps it there.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sinusim.controller.models.plant import ModelSet, StateSpace, continuous_from_discrete, zoh

MM_PER_M = 1000.0


@dataclass(frozen=True)
class TrackingModel:
    """Discrete position-output vertices in scaled units.

    Attributes
    ----------
    model : ModelSet
        The velocity-form set it was built from.
    A, B, C : tuple of ndarray
        Per region: A (n x n), B (n x 1), C (1 x n) with y = position [mm].
    ramp_state_per_mm_s, ramp_force_per_mm_s : tuple of ndarray / float
        Per region: the steady state and device force [N] per 1 mm/s of
        constant velocity (position entry 0).
    velocity_row : tuple of ndarray
        Per region: the row v with v @ z = the model's own velocity output
        (the hand velocity of eq 34) [mm/s]; in the derived set it is the
        state v_h, in the paper's set a mix of its states (its C of eq 35-37).
    """

    model: ModelSet
    A: tuple[NDArray[np.float64], ...]
    B: tuple[NDArray[np.float64], ...]
    C: tuple[NDArray[np.float64], ...]
    ramp_state_per_mm_s: tuple[NDArray[np.float64], ...]
    ramp_force_per_mm_s: tuple[float, ...]
    velocity_row: tuple[NDArray[np.float64], ...]

    @property
    def ts(self) -> float:
        return self.model.ts

    @property
    def n_states(self) -> int:
        return self.A[0].shape[0]

    @property
    def n_regions(self) -> int:
        return len(self.A)

    def region_of(self, position_mm: float) -> int:
        """p(y) for a measured position in mm."""
        return int(self.model.region_of(position_mm / MM_PER_M))

    def target(self, region: int, r_mm: float, r_dot_mm_s: float) -> tuple[NDArray[np.float64], float]:
        """(z_s, F_s): the target state and device force [N] for reference r, r'."""
        z = self.ramp_state_per_mm_s[region] * r_dot_mm_s
        z[-1] = r_mm
        return z, self.ramp_force_per_mm_s[region] * r_dot_mm_s


def with_position_state(cont: StateSpace) -> StateSpace:
    """Append p' = y to a continuous velocity-output model; the new output is p."""
    n = cont.n_states
    a = np.zeros((n + 1, n + 1))
    a[:n, :n] = cont.A
    a[n, :n] = cont.C[0]
    b = np.vstack([cont.B, [[0.0]]])
    c = np.zeros((1, n + 1))
    c[0, n] = 1.0
    return StateSpace(a, b, c)


def build_tracking_model(model: ModelSet) -> TrackingModel:
    """Add the position state to every region and discretise (ZOH at ``model.ts``).

    All states are scaled from SI to mm (velocities to mm/s) except those
    already in N; the derived set's spring-force state w stays in N.
    """
    cont = model.continuous or tuple(continuous_from_discrete(r) for r in model.regions)
    n = model.n_states + 1
    # Derived set: [v_d m/s, v_h m/s, w N, p m]; the paper's states have no stated
    # unit, so they are scaled like its output (m/s -> mm/s).
    scale = np.full(n, MM_PER_M)
    if model.name == "derived":
        scale[2] = 1.0
    t = np.diag(scale)
    t_inv = np.diag(1.0 / scale)
    a_list, b_list, c_list, ramp_x, ramp_u, vel = [], [], [], [], [], []
    for c in cont:
        d = zoh(with_position_state(c), model.ts)
        a = t @ d.A @ t_inv
        b = t @ d.B
        a_list.append(a)
        b_list.append(b)
        c_list.append(MM_PER_M * d.C @ t_inv)  # output in mm, like the state
        vel.append(np.append(MM_PER_M * c.C[0] @ t_inv[:-1, :-1], 0.0))  # velocity output, mm/s
        # Steady ramp of the velocity subsystem: A_c x + B_c u = 0, C_c x = v (SI, continuous).
        k = c.n_states
        m = np.block([[c.A, c.B], [c.C, np.zeros((1, 1))]])
        rhs = np.zeros(k + 1)
        rhs[-1] = 1.0 / MM_PER_M  # 1 mm/s in m/s
        sol = np.linalg.solve(m, rhs)
        z = np.zeros(n)
        z[:k] = scale[:k] * sol[:k]
        ramp_x.append(z)
        ramp_u.append(float(sol[k]))
    for arr in (*a_list, *b_list, *c_list, *ramp_x, *vel):
        arr.setflags(write=False)
    return TrackingModel(model, tuple(a_list), tuple(b_list), tuple(c_list), tuple(ramp_x), tuple(ramp_u), tuple(vel))


@dataclass(frozen=True)
class EstimatorModel:
    """The vertices the observer runs on: the tracking model, optionally with an input disturbance.

    With ``disturbance`` the state is [z; d]: z(k+1) = A z + B (F + d), d(k+1) = d,
    y = C z, where d [N] is a constant force the model misses (gain error, arm,
    friction); its estimate corrects the feed-forward (docs/CONTROLLER.md, section 9).
    """

    A: tuple[NDArray[np.float64], ...]
    B: tuple[NDArray[np.float64], ...]
    C: tuple[NDArray[np.float64], ...]
    disturbance: bool

    @property
    def n_states(self) -> int:
        return self.A[0].shape[0]


def estimator_model(tm: TrackingModel, *, disturbance: bool) -> EstimatorModel:
    """The observer's model: ``tm`` itself, or ``tm`` augmented with the input disturbance d."""
    if not disturbance:
        return EstimatorModel(tm.A, tm.B, tm.C, False)
    n = tm.n_states
    a_list, b_list, c_list = [], [], []
    for a, b, c in zip(tm.A, tm.B, tm.C):
        aa = np.zeros((n + 1, n + 1))
        aa[:n, :n] = a
        aa[:n, n] = b[:, 0]
        aa[n, n] = 1.0
        bb = np.vstack([b, [[0.0]]])
        cc = np.append(c[0], 0.0)[None, :]
        for arr in (aa, bb, cc):
            arr.setflags(write=False)
        a_list.append(aa)
        b_list.append(bb)
        c_list.append(cc)
    return EstimatorModel(tuple(a_list), tuple(b_list), tuple(c_list), True)
