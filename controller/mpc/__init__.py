"""The quasi-min-max output-feedback MPC with a delta-u cost, its online solvers, and the baselines.

- ``qmm``: the design and the cvxpy reference step (``qmm-du``), with the
  paper's u-cost (``qmm-u``) and Kothare's robust MPC (``kothare``) as
  baselines posed by the same code;
- ``fast_qmm``: the same problem posed directly in Clarabel with exact
  reductions (``qmm-du-fast``), the reference for the reduced form that the
  interior-point method and the 1 kHz law's offline design use;
- ``ipm_qmm`` (+ ``ipm_kernel``, compiled): the same optimum by a dedicated
  interior-point method (``qmm-du-ipm``), the exact online solver;
- ``rt_qmm``: the 1 kHz law, an offline robust ellipsoid with a closed-form
  first move (``qmm-du-rt``);
- ``pd``: the tuned PD (impedance) baseline.
"""

from sinusim.controller.mpc.fast_qmm import FastQmmController, design_fast_qmm
from sinusim.controller.mpc.ipm_qmm import IpmQmmController, design_ipm_qmm
from sinusim.controller.mpc.pd import PdController, design_pd
from sinusim.controller.mpc.qmm import MpcParams, MpcStep, QmmController, design_qmm
from sinusim.controller.mpc.rt_qmm import RtQmmController, design_rt_qmm

__all__ = [
    "FastQmmController", "design_fast_qmm", "IpmQmmController", "design_ipm_qmm", "PdController", "design_pd",
    "MpcParams", "MpcStep", "QmmController", "design_qmm", "RtQmmController", "design_rt_qmm",
]
