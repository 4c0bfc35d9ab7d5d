"""Seeded synthetic operators: arms, push shapes and skills, for populations and trainees.

An operator is an ``OperatorSpec``: a true arm (Table 3 with each of
(m, k1, k2, b1, b2) scaled by a factor in 0.7-1.3), an indentation rate
in the law's range (40-100 mm/min, where the force drops at fracture,
docs/REPRODUCTION.md D6), a push shape, and an ``OperatorSkill``.
``operator_profile`` turns it into a force-vs-time ``Profile`` by driving
the admittance virtual tool against the tissue (as ``generate_profile`` of
the shipped profiles does), so the operator reacts to the fracture it
feels, and ``simulate`` replays it in closed loop on the operator's arm.

Push shapes (each drawn per operator, see ``draw_operator``):

* a rate-tracking push whose target rate wanders (Ornstein-Uhlenbeck, 0.4 s
  correlation) with the skill's coefficient of variation;
* hesitations (the target rate drops to 0 for 0.15-0.5 s);
* an overshoot (a brisk push: the target rate raised by up to 80 % for 0.3 s);
* a hold near the fracture force (the force frozen at 85-97 % of F_f(v) for
  0.2-0.8 s before pushing on);
* the reaction to the fracture after the skill's delay (x 0.7-1.3): a release
  whose speed and depth follow ``stop_firmness``; an infirm operator keeps
  pushing (60-100 % of the fracture force for 0.4-1.2 s) and drives the tool
  into the 50 mm travel stop.

The trial starts either above the tissue (``start_depth_mm`` < 0: free
approach, then contact) or pre-indented at rest (> 0), the operator holding the
tissue's static force; the population uses pre-indented starts 1.5-3 s of
loading before the fracture, because a loading phase from the surface at
40-100 mm/min lasts 9-25 s and the reference solver costs 25-100 ms a step
(docs/BENCHMARKS.md).

Everything is a function of the seed: ``draw_population(n, seed)`` always
gives the same operators, and ``operator_profile`` the same forces.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

import numpy as np

from sinusim.controller.models.plant import ArmParams, DeviceParams
from sinusim.controller.models.tissue import (
    TissueParams,
    TissuePhase,
    fracture_displacement_mm,
    fracture_force_gf,
    loading_force_gf,
    static_stiffness_gf_per_mm,
)
from sinusim.controller.models.virtual_env import VirtualEnvironment, VirtualToolParams
from sinusim.controller import paper
from sinusim.controller.params import ControllerParams, OperatorParams, RigParams
from sinusim.controller.simulation.profiles import Profile

#: The law's range of indentation rates used here [mm/min] (docs/REPRODUCTION.md D6).
RATE_RANGE_MM_MIN: tuple[float, float] = (40.0, 100.0)
#: Each arm parameter is Table 3's times a factor in 1 -/+ this.
ARM_SPREAD = 0.3
#: A drawn device's damping a_i and gain b_i are eq (3)'s times a factor in 1 -/+ this (one factor for the three a_i,
#: one for the three b_i): a rig whose Falcon differs from the one the paper identified.
DEVICE_SPREAD = 0.3
#: Gain of the operator's rate-tracking push [N/m per s]: force rate per velocity error.
PUSH_GAIN_N_PER_M = 600.0
#: Longest profile [s]; an operator who never fractures the tissue is an error.
MAX_DURATION_S = 60.0


@dataclass(frozen=True)
class OperatorSkill:
    """How skilled a (simulated) operator is.

    Attributes
    ----------
    reaction_delay_s : float
        Time from the fracture to the start of the release [s], 0-2. Trained
        hands: ~0.1 s; novices 0.3-0.5 s.
    push_rate_cv : float
        Coefficient of variation of the push rate (standard deviation / mean of
        the target indentation rate, slowly varying) [-], 0-1. Also sets how
        likely hesitations and overshoots are.
    stop_firmness : float
        How firmly and quickly the operator stops and releases after the
        fracture [-], 0-1: 1 releases within ~30 ms down to ~0.3 N; 0 keeps
        pushing with most of the fracture force and releases slowly (plunge to
        the travel stop).
    tremor_n : float
        Amplitude of the 9 Hz physiological tremor [N], 0-1.
    """

    reaction_delay_s: float = 0.12
    push_rate_cv: float = 0.1
    stop_firmness: float = 0.8
    tremor_n: float = 0.02

    def __post_init__(self) -> None:
        for name, lo, hi in (("reaction_delay_s", 0.0, 2.0), ("push_rate_cv", 0.0, 1.0),
                             ("stop_firmness", 0.0, 1.0), ("tremor_n", 0.0, 1.0)):
            v = getattr(self, name)
            if not (isinstance(v, (int, float)) and math.isfinite(v) and lo <= v <= hi):
                raise ValueError(f"{name} must be a number within {lo}-{hi}, got {v!r}")


#: A trained surgeon's hand and a first-time trainee's, for the training studies.
EXPERT = OperatorSkill(reaction_delay_s=0.10, push_rate_cv=0.05, stop_firmness=0.9)
NOVICE = OperatorSkill(reaction_delay_s=0.35, push_rate_cv=0.30, stop_firmness=0.3)


@dataclass(frozen=True)
class OperatorSpec:
    """One synthetic operator: arm, rate, push shape and skill (all drawn from ``seed``).

    Times are fractions of the loading phase where named ``*_at``; forces in N,
    durations in s, depths in mm below the tissue surface.
    """

    seed: int
    skill: OperatorSkill
    arm_factors: tuple[float, float, float, float, float]
    indentation_rate_mm_min: float
    start_depth_mm: float
    hesitations: tuple[tuple[float, float], ...] = ()  # (start [s after loading starts], duration [s])
    overshoot: float = 0.0  # extra target rate, fraction
    overshoot_at_s: float = 0.0  # [s after loading starts]
    hold_fraction: float = 0.0  # of F_f(v); 0 = no hold
    hold_s: float = 0.0
    reaction_s: float = 0.12  # the skill's delay with this trial's spread
    release_s: float = 0.05  # time to go from the fracture force to the residual
    residual_n: float = 0.4  # force held while cutting after the release
    keep_pushing_s: float = 0.0  # time the fracture force is kept on after the reaction
    keep_fraction: float = 0.0  # of the fracture force, while keeping on
    cut_s: float = 0.6  # time spent at the residual before letting go
    tags: tuple[str, ...] = field(default=())

    @property
    def arm(self) -> ArmParams:
        """The operator's true arm."""
        return ArmParams().scaled(self.arm_factors)

    @property
    def name(self) -> str:
        return f"op{self.seed}"

    def start_position_m(self, tissue: TissueParams | None = None) -> float:
        """Where the tool rests at t = 0 [m]."""
        t = tissue if tissue is not None else TissueParams()
        return (t.surface_position_mm + self.start_depth_mm) / 1000.0

    def rig_params(self, *, controller: ControllerParams | None = None, tissue: TissueParams | None = None) -> RigParams:
        """Rig parameters that replay this operator: its arm and start, the given controller."""
        return RigParams(
            controller=controller if controller is not None else ControllerParams(),
            tissue=tissue if tissue is not None else TissueParams(),
            operator=OperatorParams(arm=self.arm, profile=self.name, mode="profile",
                                    start_position_m=self.start_position_m(tissue)),
        )


def draw_operator(
    seed: int,
    *,
    skill: OperatorSkill | None = None,
    arm_factors: tuple[float, float, float, float, float] | None = None,
    indentation_rate_mm_min: float | None = None,
    start_depth_mm: float | None = None,
    arm_spread: float = ARM_SPREAD,
) -> OperatorSpec:
    """One operator from ``seed``; any of skill, arm, rate and start may be given instead of drawn.

    Each arm factor is drawn in 1 -/+ ``arm_spread`` (in [0, 0.9]); the same seed with another spread draws the
    same operator otherwise.

    A drawn skill is uniform over reaction 0.05-0.35 s, rate CV 0-0.3 and
    firmness 0-1. A drawn start is pre-indented so that 1.5-3 s of loading
    remain before the fracture at the drawn rate.
    """
    if not (isinstance(arm_spread, (int, float)) and 0.0 <= arm_spread <= 0.9):
        raise ValueError(f"arm_spread must be within 0-0.9 (each arm parameter times 1 -/+ it), got {arm_spread!r}")
    rng = np.random.default_rng([int(seed), 0x5E1])
    if skill is None:
        skill = OperatorSkill(reaction_delay_s=float(rng.uniform(0.05, 0.35)), push_rate_cv=float(rng.uniform(0.0, 0.3)),
                              stop_firmness=float(rng.uniform(0.0, 1.0)), tremor_n=float(rng.uniform(0.005, 0.04)))
    else:
        rng.uniform(size=4)  # keep the rest of the draw the same whether or not the skill is given
    factors = tuple(float(f) for f in rng.uniform(1 - arm_spread, 1 + arm_spread, 5))
    if arm_factors is not None:
        factors = tuple(float(f) for f in arm_factors)
        if len(factors) != 5:
            raise ValueError(f"arm_factors must have 5 entries (m, k1, k2, b1, b2), got {len(factors)}")
    rate = float(rng.uniform(*RATE_RANGE_MM_MIN))
    if indentation_rate_mm_min is not None:
        rate = float(indentation_rate_mm_min)
    if not (RATE_RANGE_MM_MIN[0] <= rate <= RATE_RANGE_MM_MIN[1]):
        raise ValueError(f"indentation_rate_mm_min must be within {RATE_RANGE_MM_MIN[0]}-{RATE_RANGE_MM_MIN[1]}, got {rate}")
    load_s = float(rng.uniform(1.5, 3.0))
    x_f = float(fracture_displacement_mm(rate, TissueParams()))
    depth = x_f - rate / 60.0 * load_s
    if start_depth_mm is not None:
        depth = float(start_depth_mm)
    if not (math.isfinite(depth) and -40.0 <= depth < x_f):
        raise ValueError(f"start_depth_mm must be within -40 mm and the fracture depth {x_f:.2f} mm, got {depth}")
    cv = skill.push_rate_cv
    tags: list[str] = []
    n_hes = int(rng.random() < 0.3 + cv) + int(rng.random() < cv)
    hes = tuple(sorted((float(rng.uniform(0.1, 0.7) * load_s), float(rng.uniform(0.15, 0.5))) for _ in range(n_hes)))
    if hes:
        tags.append("hesitation")
    overshoot = float(rng.uniform(0.2, 0.8)) if rng.random() < 0.3 + cv else 0.0
    overshoot_at = float(rng.uniform(0.2, 0.8) * load_s)
    if overshoot:
        tags.append("overshoot")
    hold = rng.random() < 0.3
    hold_fraction = float(rng.uniform(0.85, 0.97)) if hold else 0.0
    hold_s = float(rng.uniform(0.2, 0.8)) if hold else 0.0
    if hold:
        tags.append("hold")
    reaction = skill.reaction_delay_s * float(rng.uniform(0.7, 1.3))
    firm = skill.stop_firmness
    release = 0.02 + 0.45 * (1.0 - firm) * float(rng.uniform(0.5, 1.5))
    if release < 0.05:
        tags.append("fast-release")
    residual = 0.2 + 1.0 * (1.0 - firm) * float(rng.uniform(0.5, 1.5))
    keep_s = keep_frac = 0.0
    if rng.random() < 0.6 * (1.0 - firm) ** 2 + 0.05:
        keep_s, keep_frac = float(rng.uniform(0.4, 1.2)), float(rng.uniform(0.6, 1.0))
        tags.append("keeps-pushing")
    tags.append("late-reaction" if reaction > 0.25 else "early-reaction")
    return OperatorSpec(seed=int(seed), skill=skill, arm_factors=factors, indentation_rate_mm_min=rate,  # type: ignore[arg-type]
                        start_depth_mm=float(depth), hesitations=hes, overshoot=overshoot, overshoot_at_s=overshoot_at,
                        hold_fraction=hold_fraction, hold_s=hold_s, reaction_s=reaction, release_s=release,
                        residual_n=residual, keep_pushing_s=keep_s, keep_fraction=keep_frac,
                        cut_s=float(rng.uniform(0.3, 0.8)), tags=tuple(tags))


def draw_population(n: int, seed: int, *, skill: OperatorSkill | None = None,
                    arm_spread: float = ARM_SPREAD) -> tuple[OperatorSpec, ...]:
    """``n`` operators drawn from ``seed`` (operator i from the seed pair (seed, i)); same seed, same operators.
    ``arm_spread`` widens or narrows the arms around Table 3 (``draw_operator``).

    At least a fifth of any population of five or more keeps pushing after the
    fracture (into the travel stop): the draws of the most infirm are made so.
    """
    if not (isinstance(n, int) and 1 <= n <= 10000):
        raise ValueError(f"n must be an integer within 1-10000, got {n!r}")
    ops = [draw_operator(int(seed) * 100003 + i, skill=skill, arm_spread=arm_spread) for i in range(n)]
    need = n // 5 - sum("keeps-pushing" in o.tags for o in ops)
    if need > 0 and skill is None:
        rng = np.random.default_rng([int(seed), 0xF1])
        others = sorted((i for i, o in enumerate(ops) if "keeps-pushing" not in o.tags), key=lambda i: ops[i].skill.stop_firmness)
        for i in others[:need]:
            o = ops[i]
            ops[i] = replace(o, keep_pushing_s=float(rng.uniform(0.4, 1.2)), keep_fraction=float(rng.uniform(0.6, 1.0)),
                             tags=tuple(t for t in o.tags if t != "fast-release") + ("keeps-pushing",))
    return tuple(ops)


def operator_profile(
    spec: OperatorSpec,
    *,
    ts: float = 0.005,
    tissue: TissueParams | None = None,
    tool: VirtualToolParams | None = None,
) -> Profile:
    """The force [N] vs time [s] the operator applies, reacting to the virtual tool it pushes.

    The operator sees the tool through the admittance law alone (the force
    it applies moves the tool against the tissue), so the profile is the one
    it would apply on the rig up to the load cell's noise.
    """
    tissue = tissue if tissue is not None else TissueParams()
    rng = np.random.default_rng([spec.seed, 0x9F])
    start = spec.start_position_m(tissue)
    venv = VirtualEnvironment(tool, tissue, start_m=start)
    sk = spec.skill
    v_rate = spec.indentation_rate_mm_min / 60000.0  # m/s
    f_frac_target = float(fracture_force_gf(spec.indentation_rate_mm_min, tissue)) * paper.GRAM_FORCE_N
    if spec.start_depth_mm > 0:
        # At rest, pre-indented: the operator holds the tissue's force at the lowest rate.
        f_push = float(loading_force_gf(spec.start_depth_mm, tissue.rate_min_mm_min, tissue)) * paper.GRAM_FORCE_N
    else:
        f_push = 0.0
    penetration_n = 0.6
    tremor_phase = float(rng.uniform(0, 2 * math.pi))
    ou, ou_tau = 0.0, 0.4
    t = 0.0
    load_t0: float | None = 0.0 if spec.start_depth_mm > 0 else None
    hold_t0: float | None = None
    fracture_t: float | None = None
    f_at_fracture = 0.0
    ts_out, f_out = [], []
    st = venv.step(f_push, 0.0 + 1e-9)
    end_t = math.inf
    while t < end_t:
        if t > MAX_DURATION_S:
            raise ValueError(f"operator {spec.name}: no fracture within {MAX_DURATION_S} s")
        ou += -ou * ts / ou_tau + math.sqrt(2.0 * ts / ou_tau) * float(rng.standard_normal())
        if fracture_t is not None:
            since = t - fracture_t
            t_rel = spec.reaction_s + spec.keep_pushing_s
            if since < spec.reaction_s:
                f = f_at_fracture
            elif since < t_rel:
                f = f_at_fracture * spec.keep_fraction
            elif since < t_rel + spec.release_s:
                f0 = f_at_fracture * (spec.keep_fraction if spec.keep_pushing_s > 0 else 1.0)
                f = f0 + (spec.residual_n - f0) * (since - t_rel) / spec.release_s
            elif since < t_rel + spec.release_s + spec.cut_s:
                f = spec.residual_n
            else:
                let_go = 0.1 + 0.3 * (1.0 - sk.stop_firmness)
                f = spec.residual_n * max(0.0, 1.0 - (since - t_rel - spec.release_s - spec.cut_s) / let_go)
                if f == 0.0 and end_t == math.inf:
                    end_t = t + 0.3
            f_push = f
        elif load_t0 is None:
            f = penetration_n * min(t / 0.4, 1.0)
            if st.phase is TissuePhase.LOADING:
                load_t0, f_push = t, penetration_n
        else:
            tl = t - load_t0
            target = v_rate * max(0.0, 1.0 + sk.push_rate_cv * ou)
            if any(a <= tl < a + d for a, d in spec.hesitations):
                target = 0.0
            if spec.overshoot and spec.overshoot_at_s <= tl < spec.overshoot_at_s + 0.3:
                target *= 1.0 + spec.overshoot
            holding = False
            if spec.hold_fraction > 0 and f_push >= spec.hold_fraction * f_frac_target:
                hold_t0 = t if hold_t0 is None else hold_t0
                holding = t - hold_t0 < spec.hold_s
            if not holding:
                # The hand anticipates the tissue's stiffness (force rate = stiffness x target rate) and
                # corrects the rate error it sees; without the first term the rate lags by half.
                depth_mm = max(venv.r * 1000.0 - tissue.surface_position_mm, 0.0)
                k_n_per_m = float(static_stiffness_gf_per_mm(depth_mm, tissue)) * paper.GRAM_FORCE_N * 1000.0
                f_dot = k_n_per_m * target + PUSH_GAIN_N_PER_M * (target - st.reference_velocity_m_s)
                f_push = max(f_push + ts * f_dot, 0.3)
            f = f_push
        f += sk.tremor_n * math.sin(2 * math.pi * 9.0 * t + tremor_phase) + 0.25 * sk.tremor_n * float(rng.standard_normal())
        f = max(f, 0.0)
        st = venv.step(f, ts)
        if st.fracture_just_happened and fracture_t is None:
            fracture_t, f_at_fracture = t, f
        ts_out.append(t)
        f_out.append(f)
        t += ts
    return Profile(spec.name, np.round(np.array(ts_out), 9), np.array(f_out))


def skill_profile(
    skill: OperatorSkill,
    seed: int,
    *,
    arm_factors: tuple[float, float, float, float, float] | None = None,
    indentation_rate_mm_min: float | None = None,
    start_depth_mm: float | None = None,
    ts: float = 0.005,
) -> tuple[OperatorSpec, Profile]:
    """(skill, seed, arm, rate, start) -> the operator and its force profile: one trial of a trainee of this skill.

    ``start_depth_mm`` < 0 starts above the tissue (a whole trial with the
    free approach, e.g. -10 for the rig's default start at -15 mm).
    """
    spec = draw_operator(seed, skill=skill, arm_factors=arm_factors, indentation_rate_mm_min=indentation_rate_mm_min,
                         start_depth_mm=start_depth_mm)
    return spec, operator_profile(spec, ts=ts)


def draw_device(seed: int) -> DeviceParams:
    """A device that differs from eq (3)'s, drawn from ``seed`` (an operator's seed gives that operator's rig).

    Drawn from its own stream (the seed pair (seed, 0xDE)), so the operators of a population are the same with or
    without it.
    """
    rng = np.random.default_rng([int(seed), 0xDE])
    fa, fb = (float(f) for f in rng.uniform(1 - DEVICE_SPREAD, 1 + DEVICE_SPREAD, 2))
    nominal = DeviceParams()
    return DeviceParams(damping_per_s=tuple(fa * a for a in nominal.damping_per_s),  # type: ignore[arg-type]
                        gain_per_kg=tuple(fb * b for b in nominal.gain_per_kg),  # type: ignore[arg-type]
                        region_bounds_m=nominal.region_bounds_m)
