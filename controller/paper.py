"""Every number taken from the paper, in one place, with its equation or table.

Sadeghnejad et al., "Using an Improved Output Feedback MPC Approach for
Developing a Haptic Virtual Training System" (the spec in
``shared/paper/haptic-qmm-mpc-ess.md``). Units are the paper's own: the tissue
law (eq 1-2, Tables 1-2) is in mm, mm/min and gram-force (see
``docs/REPRODUCTION.md`` for that reading); everything else is SI.

Nothing else in the code base may hard-code one of these values.
"""

from __future__ import annotations

import math

# --- Tissue fracture law, eq (2) and Table 1 (x in mm, v in mm/min, F in gf) ---
#: Table 1, F_s(x) = 0.008 x^3 + 2.087 x^2 + 8.766 x (highest power first).
STATIC_FORCE_COEFFS_GF: tuple[float, ...] = (0.008, 2.087, 8.766, 0.0)
#: Eq (2), x_f(v) = 0.0001 v^2 - 0.0575 v + 19.21.
FRACTURE_DISPLACEMENT_COEFFS_MM: tuple[float, ...] = (0.0001, -0.0575, 19.21)
#: Table 1, F_f(v) = 0.001 v^2 - 1.176 v + 697.1.
FRACTURE_FORCE_COEFFS_GF: tuple[float, ...] = (0.001, -1.176, 697.1)
#: Table 1, a(v) = 1e-7 v^4 - 7e-5 v^3 + 0.0101 v^2 + 0.0485 v - 79.313.
CUTTING_SLOPE_COEFFS_GF_PER_MM: tuple[float, ...] = (1e-7, -7e-5, 0.0101, 0.0485, -79.313)
#: Table 2, K.
RELAXATION_K: float = 63.62
#: Table 2, B.
RELAXATION_B: float = 0.021
#: 1 gram-force in newtons (the unit reading of Tables 1-2).
GRAM_FORCE_N: float = 9.80665e-3

# --- Haptic interface, eq (3): x'' + a_i x' = b_i F, regions split at +/-10 mm ---
#: Eq (3), a_i [1/s], from the most negative region up.
DEVICE_DAMPING_PER_S: tuple[float, float, float] = (16.2, 22.0, 37.1)
#: Eq (3), b_i [1/kg], from the most negative region up.
DEVICE_GAIN_PER_KG: tuple[float, float, float] = (2.02, 1.916, 1.289)
#: Eq (3), region boundaries [m].
REGION_BOUNDS_M: tuple[float, float] = (-0.010, 0.010)

# --- Human arm, Table 3 (five-parameter model of eq 33/34) ---
ARM_MASS_KG: float = 0.89
ARM_K1_N_PER_M: float = 24.06
ARM_K2_N_PER_M: float = 42.93
ARM_B1_N_S_PER_M: float = 5.60
ARM_B2_N_S_PER_M: float = 14.04

# --- Discretisation, Section 3.3 ---
SAMPLE_TIME_S: float = 0.005

# --- Published discrete matrices, eqs (35)-(37), verbatim (the 1e-3 factor applied) ---
PAPER_A: tuple[tuple[tuple[float, ...], ...], ...] = (
    ((879.7e-3, -64.3e-3, -42.61e-3), (150.3e-3, 994.8e-3, -3.482e-3), (6.141e-3, 79.86e-3, 999.9e-3)),
    ((853.1e-3, -71.38e-3, -57.73e-3), (148.1e-3, 994.2e-3, -4.74e-3), (6.141e-3, 79.86e-3, 999.9e-3)),
    ((789.9e-3, -88.16e-3, -93.57e-3), (142.7e-3, 992.8e-3, -7.779e-3), (5.934e-3, 79.81e-3, 999.8e-3)),
)
PAPER_B: tuple[tuple[float, ...], ...] = (
    (2.349e-3, 0.1919e-3, 0.005171e-3),
    (2.314e-3, 0.19e-3, 0.005133e-3),
    (2.230e-3, 0.1854e-3, 0.00504e-3),
)
PAPER_C: tuple[tuple[float, ...], ...] = (
    (0.0, 0.3891, 0.2637),
    (0.0, 0.3691, 0.2502),
    (0.0, 0.2483, 0.1683),
)

# --- Observer, Section 4.1 and eq (38) ---
OBSERVER_DECAY_RATE: float = math.sqrt(0.7)
OBSERVER_X0: tuple[float, float, float] = (0.0, 0.0, 0.001)
OBSERVER_XHAT0: tuple[float, float, float] = (0.0, 0.0, 0.0015)
OBSERVER_STEP_N: float = 5.0
#: Eq (38), P_e (x 1e8). The printed "-.02415" in row 3 is read as -0.2415 (symmetry).
PAPER_OBSERVER_P: tuple[tuple[float, float, float], ...] = (
    (0.1004e8, -0.3294e8, -0.2415e8),
    (-0.3294e8, 3.3957e8, 2.3057e8),
    (-0.2415e8, 2.3057e8, 1.6150e8),
)
#: Eq (38), Y_e (x 1e8).
PAPER_OBSERVER_Y: tuple[float, float, float] = (-0.0804e8, 4.6058e8, 3.1403e8)
#: Eq (38), the printed gain L_p.
PAPER_OBSERVER_L: tuple[float, float, float] = (-54.4612, 253.5053, -368.1313)

# --- MPC settings, Section 4.2 ---
MPC_STATE_WEIGHT: float = 1.5  # "L = 1.5 I_4x4" (the state weight Q)
MPC_INPUT_WEIGHT: float = 1.0  # R
MPC_EPSILON: float = 0.001  # eq (13)
#: Section 4.2: |u_c| <= 10 - F_s [N].
FORCE_LIMIT_N: float = 10.0

# --- Table 4: RMSD [%] of tracking, simulation and experiment, trials 1-3 ---
TABLE4_RMSD_SIMULATION_PERCENT: tuple[float, float, float] = (1.5, 2.5, 2.9)
TABLE4_RMSD_EXPERIMENT_PERCENT: tuple[float, float, float] = (2.1, 3.2, 3.9)

# --- Load cell, Section 2 ---
SERIAL_BAUD: int = 9600
LOAD_CELL_CAPACITY_KGF: float = 5.0
