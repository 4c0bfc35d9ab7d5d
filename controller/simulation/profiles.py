"""Operator force profiles (Fig. 8 analogues): loading, validation and the generator.

A profile is a ``t,force`` CSV (seconds, newtons, header required, time
strictly increasing, finite forces; ``read_force_csv`` says which other
spellings it reads, among them a trial's CSV export). Three synthetic ones ship in
``controller/simulation/data/`` (slow, medium and fast indentation), each with the arm
the simulated operator has when it is replayed (``SHIPPED_PROFILES``).

The generator (``generate_profile``) drives the virtual tool with a
reactive synthetic operator through the three phases of Section 4.2: a
linear rise, a slight drop at surface penetration, a nonlinear rise until
the tissue fractures, a sharp drop after a reaction delay, then cutting and
release. ``python -m sinusim.controller.simulation.profiles`` regenerates the shipped files.
"""

from __future__ import annotations

import csv
import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import NDArray

from sinusim.controller.models.plant import ArmParams
from sinusim.controller.models.tissue import TissueParams, TissuePhase
from sinusim.controller.models.virtual_env import VirtualEnvironment, VirtualToolParams
from sinusim.controller.params import ControllerParams, OperatorParams, RigParams

DATA_DIR = Path(__file__).with_name("data")


@dataclass(frozen=True)
class Profile:
    """An operator force profile: time [s] and force [N], equally long."""

    name: str
    t: NDArray[np.float64]
    force_n: NDArray[np.float64]

    @property
    def duration_s(self) -> float:
        return float(self.t[-1] - self.t[0])

    def force_at(self, t: float) -> float:
        """Force at time ``t`` [s], linearly interpolated, held past the ends."""
        return float(np.interp(t, self.t, self.force_n))


@dataclass(frozen=True)
class ProfileSpec:
    """How a shipped profile is generated and replayed."""

    indentation_rate_mm_min: float
    arm_factors: tuple[float, float, float, float, float]
    seed: int


#: Slow, medium and fast indentation; the arm factors multiply (m, k1, k2, b1, b2)
#: of Table 3, so the three simulated operators differ (eq 33 sees only ratios). The
#: rates stay within 40-100 mm/min, where F_f(v) <= F_1(x_f(v)) and the
#: force drops at fracture (docs/REPRODUCTION.md, D6).
SHIPPED_PROFILES: dict[str, ProfileSpec] = {
    "slow": ProfileSpec(indentation_rate_mm_min=45.0, arm_factors=(1.15, 0.85, 1.1, 0.9, 1.15), seed=1),
    "medium": ProfileSpec(indentation_rate_mm_min=70.0, arm_factors=(1.0, 1.0, 1.0, 1.0, 1.0), seed=2),
    "fast": ProfileSpec(indentation_rate_mm_min=100.0, arm_factors=(0.85, 1.2, 0.9, 1.15, 0.85), seed=3),
}


class ProfileError(ValueError):
    """A profile file that cannot be used; the message names the problem."""


#: Header names accepted for the time [s] and the force [N] column (``force_n`` is the measured force of a
#: trial's CSV export, so a recorded trial replays as it was downloaded).
#: Largest |force| a profile may push with [N]: the paper's load cell reads 5 kgf (49 N).
MAX_FORCE_N = 50.0
TIME_COLUMNS: tuple[str, ...] = ("t", "t_s", "time", "time_s")
FORCE_COLUMNS: tuple[str, ...] = ("force", "force_n")


def _number(cell: str) -> float:
    """A CSV cell as a number; Python's ``float`` also reads "1_0" as 10, which no spreadsheet writes."""
    if "_" in cell:
        raise ValueError(cell)
    return float(cell)


def read_force_csv(path: Path) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Read and validate a ``t,force`` CSV (the one reader for profiles and replay).

    The header names a time column [s] (``TIME_COLUMNS``) and a force column [N] (``FORCE_COLUMNS``) in any
    order, case-insensitive; other columns, blank lines and ``#`` comment lines before the header (a trial
    export's units line) are ignored, as is a UTF-8 byte-order mark. A header split by ``;`` and not ``,``
    (a spreadsheet in a decimal-comma locale) reads ``;`` as the separator and ``,`` as the decimal mark, and
    so does Excel's ``sep=;`` first line (``sep=X`` makes X the separator).
    A row whose force cell is empty (a trial export's tick without a fresh sensor reading) is skipped. Values
    must be finite and the time strictly increasing. ``ProfileError`` names the file and line.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except OSError as exc:
        raise ProfileError(f"{path}: cannot read the file: {exc.strerror or exc}") from None
    except UnicodeDecodeError:
        raise ProfileError(f"{path}: cannot read the file: not UTF-8 text") from None
    lines = text.splitlines()
    first = next((i for i, line in enumerate(lines) if line.strip() and not line.lstrip().startswith("#")), None)
    if first is None:
        raise ProfileError(f"{path}: empty file (expected a 't,force' header and rows)")
    # Excel's separator hint ("sep=;" as the first line, quoted or not) names the separator outright.
    hint = re.fullmatch(r'"?sep=(.)"?', lines[first].strip(" "), flags=re.IGNORECASE)  # not strip(): sep=<tab>
    if hint is not None:
        first = next((i for i in range(first + 1, len(lines)) if lines[i].strip()), None)
        if first is None:
            raise ProfileError(f"{path}: only a 'sep=' line (expected a 't,force' header and rows)")
    separator = hint.group(1) if hint is not None else None
    semicolon = separator == ";" or (separator is None and ";" in lines[first] and "," not in lines[first])
    reader = csv.reader(lines[first:], delimiter=separator or (";" if semicolon else ","))
    header = next(reader)
    names = [h.strip().lower() for h in header]
    t_col = next((names.index(n) for n in TIME_COLUMNS if n in names), None)
    f_col = next((names.index(n) for n in FORCE_COLUMNS if n in names), None)
    if t_col is None or f_col is None:
        raise ProfileError(
            f"{path}: line {first + 1}: header must name a time column ({', '.join(TIME_COLUMNS)}) and a force "
            f"column ({', '.join(FORCE_COLUMNS)}), got {','.join(header)!r}")
    times: list[float] = []
    forces: list[float] = []
    for line_no, row in enumerate(reader, start=first + 2):
        if not row or all(not cell.strip() for cell in row):
            continue
        if f_col < len(row) and not row[f_col].strip() and row[t_col:t_col + 1] and row[t_col].strip():
            continue  # a trial export's tick without a fresh sensor reading: the replay holds the force before it
        try:
            cells = (row[t_col], row[f_col])
            t_s, force_n = (_number(c.replace(",", ".") if semicolon else c) for c in cells)
        except (IndexError, ValueError):
            raise ProfileError(f"{path}: line {line_no}: expected numbers t,force, got {','.join(row)!r}") from None
        if not (math.isfinite(t_s) and math.isfinite(force_n)):
            raise ProfileError(f"{path}: line {line_no}: non-finite value (t={t_s}, force={force_n})")
        if abs(force_n) > MAX_FORCE_N:
            raise ProfileError(f"{path}: line {line_no}: a force of {force_n:.3g} N is beyond +-{MAX_FORCE_N:g} N "
                               "(the load cell's range)")
        if times and t_s <= times[-1]:
            raise ProfileError(f"{path}: line {line_no}: time {t_s} s is not after the previous {times[-1]} s")
        times.append(t_s)
        forces.append(force_n)
    if not times:
        raise ProfileError(f"{path}: no data rows after the header")
    return np.array(times), np.array(forces)


def load_profile(source: str | Path) -> Profile:
    """Load a shipped profile by name or any ``t,force`` CSV by path (>= 2 samples), its time from its first row."""
    name = str(source)
    if name in SHIPPED_PROFILES:
        path = DATA_DIR / f"{name}.csv"
    else:
        path = Path(source)
        if not path.exists():
            raise ProfileError(f"no profile {name!r}: not a shipped name ({', '.join(SHIPPED_PROFILES)}) nor a file")
        name = path.stem
    t, f = read_force_csv(path)
    if t.size < 2:
        raise ProfileError(f"{path}: fewer than 2 samples, so no duration")
    # Played from its first row, as the replay sensor plays it: a trace cut from a longer recording (first t of
    # 5 s) would otherwise hold its first force for 5 s and lose its last 5 s.
    return Profile(name, t - t[0], f)


def save_profile(profile: Profile, path: Path) -> None:
    """Write ``t,force`` CSV."""
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["t", "force"])
        for tv, fv in zip(profile.t, profile.force_n):
            w.writerow([f"{tv:.4f}", f"{fv:.5f}"])


def generate_profile(
    name: str,
    *,
    indentation_rate_mm_min: float,
    seed: int,
    ts: float = 0.005,
    penetration_force_n: float = 0.6,
    push_gain_n_per_m: float = 600.0,
    cutting_force_n: float = 0.5,
    reaction_s: float = 0.12,
    tremor_n: float = 0.02,
    tissue: TissueParams | None = None,
    tool: VirtualToolParams | None = None,
    start_m: float = -0.015,
) -> Profile:
    """A synthetic operator who pushes at a steady rate until the tissue gives way.

    Phases (Section 4.2, Fig. 8): a linear rise in free space up to
    ``penetration_force_n``; a slight drop as the tool meets the surface; a
    push that integrates the rate error (``push_gain_n_per_m`` [N/m] times
    the velocity error, per second), which rises nonlinearly with the tissue
    stiffness; after fracture and ``reaction_s`` [s] a sharp drop to
    ``cutting_force_n``, then cutting at the loading rate again, then release.

    Parameters
    ----------
    indentation_rate_mm_min : float
        The rate the operator aims for while loading [mm/min].
    """
    rng = np.random.default_rng(seed)
    venv = VirtualEnvironment(tool, tissue, start_m=start_m)
    v_target = indentation_rate_mm_min / 60000.0  # m/s
    t_lin, t_drop, cut_s, release_s = 0.6, 0.15, 1.5, 0.6
    ts_list, f_list = [], []
    t, f_push = 0.0, 0.0
    contact_t: float | None = None
    fracture_t: float | None = None
    f_at_fracture = 0.0
    st = venv.step(0.0, ts)
    tremor_phase = rng.uniform(0, 2 * math.pi)
    while True:
        if fracture_t is not None:
            since = t - fracture_t
            if since < reaction_s:
                f = f_at_fracture
            elif since < reaction_s + 0.05:
                f = f_at_fracture + (cutting_force_n - f_at_fracture) * (since - reaction_s) / 0.05
                f_push = cutting_force_n
            elif since < reaction_s + 0.05 + cut_s:
                # Cutting: back to pushing at the loading rate through the damaged tissue.
                f_push += ts * push_gain_n_per_m * (v_target - st.reference_velocity_m_s)
                f_push = max(f_push, 0.0)
                f = f_push
            else:
                f = f_push * max(0.0, 1.0 - (since - reaction_s - 0.05 - cut_s) / release_s)
                if since > reaction_s + 0.05 + cut_s + release_s + 0.3:
                    break
        elif contact_t is None:
            f = penetration_force_n * min(t / t_lin, 1.0)
            if st.phase is TissuePhase.LOADING:
                contact_t = t
                f_push = 0.8 * penetration_force_n
        elif t - contact_t < t_drop:
            f = penetration_force_n - 0.2 * penetration_force_n * (t - contact_t) / t_drop
        else:
            f_push += ts * push_gain_n_per_m * (v_target - st.reference_velocity_m_s)
            f_push = max(f_push, 0.5 * penetration_force_n)
            f = f_push
        f += tremor_n * math.sin(2 * math.pi * 9.0 * t + tremor_phase) + 0.5 * tremor_n * rng.standard_normal()
        f = max(f, 0.0)
        st = venv.step(f, ts)
        if st.phase is TissuePhase.FRACTURED and fracture_t is None:
            fracture_t, f_at_fracture = t, f
        ts_list.append(t)
        f_list.append(f)
        t += ts
        if t > 120.0:
            raise ValueError(f"profile {name!r}: no fracture within 120 s")
    return Profile(name, np.round(np.array(ts_list), 6), np.array(f_list))


def rig_params_for(profile: str, *, controller: str, model: str, formulation: str = "offset-free") -> RigParams:
    """Defaults, with the simulated arm of a shipped profile (Table 3 for a CSV) and the given formulation."""
    spec = SHIPPED_PROFILES.get(profile)
    arm = ArmParams().scaled(spec.arm_factors) if spec else ArmParams()
    return RigParams(
        controller=ControllerParams(name=controller, model=model, formulation=formulation),  # type: ignore[arg-type]
        operator=OperatorParams(arm=arm, profile=profile),
    )


def main() -> None:
    """Regenerate the shipped profiles in ``controller/simulation/data/``."""
    DATA_DIR.mkdir(exist_ok=True)
    for name, spec in SHIPPED_PROFILES.items():
        prof = generate_profile(name, indentation_rate_mm_min=spec.indentation_rate_mm_min, seed=spec.seed)
        save_profile(prof, DATA_DIR / f"{name}.csv")
        print(f"{name}: {len(prof.t)} samples, {prof.duration_s:.2f} s, peak {prof.force_n.max():.2f} N")


if __name__ == "__main__":
    main()
