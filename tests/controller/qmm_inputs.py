"""Random closed-loop inputs of a qmm-du step, shared by the solver-agreement tests."""

from __future__ import annotations

import numpy as np

from sinusim.controller.models.tracking import TrackingModel


def random_step_inputs(rng: np.random.Generator, tm: TrackingModel, *, u_max_n: float) -> dict[str, object]:
    """A state of closed-loop size: errors within 10 mm(/s), spring force and u(k-1) within 1 N,
    a feed-forward within 3 N and the tail bound it leaves."""
    nz = tm.n_states
    xi = np.concatenate([rng.uniform(-10, 10, nz - 1), rng.uniform(-1, 1, 1), rng.uniform(-1, 1, 1)])
    xi[2] = rng.uniform(-1, 1)  # spring force state [N]
    offset = float(rng.uniform(-3, 3))
    return {"xi": xi, "innovation": rng.normal(0, 0.01, nz), "u_offset_n": offset,
            "tail_bound_n": u_max_n - abs(offset)}
