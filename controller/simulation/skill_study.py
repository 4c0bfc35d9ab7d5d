"""Do the trainee metrics tell novices from experts? Simulated trials of two skills through the closed loop.

``run_skill_study`` draws ``n`` operators of each skill (``OperatorSkill``:
reaction delay, push-rate variation, stop firmness; arm, rate and push
shape drawn from the seed as for any operator), makes each one's force
profile (it reacts to the fracture it feels), replays it through the real
closed loop (true plant on the operator's arm, load cell, control stack) and
scores it with ``compute_trainee_metrics`` as the rig does. It then compares
the two groups per metric: Mann-Whitney U (two-sided), Cliff's delta and
Hedges' g, with a Holm correction over the metrics, and reports the pass rate
of each group against thresholds derived from the expert group by the
proficiency rule. ``sinusim skill-study`` runs it (docs/ASSESSMENT.md).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass

import numpy as np
from scipy import stats

from sinusim.controller.assessment.proficiency import METRICS, ProficiencyRules, derive_thresholds, judge_trial
from sinusim.controller.assessment.trainee import TraineeMetrics, compute_trainee_metrics
from sinusim.controller.params import ControllerParams, RigParams
from sinusim.controller.simulation.closed_loop import simulate
from sinusim.controller.simulation.operators import EXPERT, NOVICE, OperatorSkill, skill_profile
from sinusim.controller.stack import StackDesign, design_stack

#: Significance level of the Holm-corrected Mann-Whitney tests.
ALPHA = 0.05
#: A whole trial starts above the tissue, like the rig's (tool at -15 mm, surface at -5 mm).
WHOLE_TRIAL_START_MM = -10.0


@dataclass(frozen=True)
class MetricComparison:
    """One metric across the two groups (values in the metric's unit)."""

    key: str
    unit: str
    n_novice: int
    n_expert: int
    novice_median: float
    novice_iqr: tuple[float, float]
    expert_median: float
    expert_iqr: tuple[float, float]
    u_statistic: float
    p_value: float
    p_holm: float
    cliffs_delta: float
    hedges_g: float
    separates: bool


@dataclass(frozen=True)
class SkillStudy:
    """The study's settings, every trial's metrics, the comparison and the pass rates."""

    n: int
    seed: int
    controller: str
    model: str
    whole_trial: bool
    novice: OperatorSkill
    expert: OperatorSkill
    novice_trials: tuple[TraineeMetrics, ...]
    expert_trials: tuple[TraineeMetrics, ...]
    comparisons: tuple[MetricComparison, ...]
    novice_pass_rate: float
    expert_pass_rate: float

    def to_dict(self) -> dict[str, object]:
        def clean(v: object) -> object:
            if isinstance(v, float):
                return v if math.isfinite(v) else None
            if isinstance(v, dict):
                return {k: clean(x) for k, x in v.items()}
            if isinstance(v, list | tuple):
                return [clean(x) for x in v]
            return v

        return {
            "n": self.n, "seed": self.seed, "controller": self.controller, "model": self.model,
            "whole_trial": self.whole_trial, "novice": asdict(self.novice), "expert": asdict(self.expert),
            "comparisons": [clean(asdict(c)) for c in self.comparisons],
            "novice_pass_rate": self.novice_pass_rate, "expert_pass_rate": self.expert_pass_rate,
            "novice_trials": [clean(m.to_dict()) for m in self.novice_trials],
            "expert_trials": [clean(m.to_dict()) for m in self.expert_trials],
        }


def cliffs_delta(a: Sequence[float], b: Sequence[float]) -> float:
    """P(a > b) - P(a < b) over all pairs, in [-1, 1]."""
    x, y = np.asarray(a, float)[:, None], np.asarray(b, float)[None, :]
    return float((np.sum(x > y) - np.sum(x < y)) / (x.size * y.size))


def hedges_g(a: Sequence[float], b: Sequence[float]) -> float:
    """Standardised mean difference (a - b) / pooled sd, with the small-sample correction."""
    x, y = np.asarray(a, float), np.asarray(b, float)
    n1, n2 = x.size, y.size
    if n1 < 2 or n2 < 2:
        return math.nan
    sp = math.sqrt(((n1 - 1) * x.var(ddof=1) + (n2 - 1) * y.var(ddof=1)) / (n1 + n2 - 2))
    if sp == 0:
        return math.nan if x.mean() == y.mean() else math.copysign(math.inf, x.mean() - y.mean())
    return float((x.mean() - y.mean()) / sp * (1 - 3 / (4 * (n1 + n2) - 9)))


def holm(p_values: Sequence[float]) -> list[float]:
    """Holm-Bonferroni adjusted p-values (NaN stays NaN)."""
    p = np.asarray(p_values, float)
    ok = np.where(np.isfinite(p))[0]
    order = ok[np.argsort(p[ok])]
    out = np.full(p.shape, math.nan)
    running = 0.0
    for rank, i in enumerate(order):
        running = max(running, min(1.0, (ok.size - rank) * p[i]))
        out[i] = running
    return out.tolist()


def compare(novice: Sequence[TraineeMetrics], expert: Sequence[TraineeMetrics]) -> tuple[MetricComparison, ...]:
    """Per metric: medians and IQRs, Mann-Whitney U, Holm-corrected p, Cliff's delta (novice vs expert), g."""
    rows = []
    for spec in METRICS:
        a = np.array([getattr(m, spec.key) for m in novice], float)
        b = np.array([getattr(m, spec.key) for m in expert], float)
        a, b = a[np.isfinite(a)], b[np.isfinite(b)]
        if a.size and b.size:
            u, p = stats.mannwhitneyu(a, b, alternative="two-sided")
        else:
            u, p = math.nan, math.nan
        q = lambda v: (float(np.percentile(v, 25)), float(np.percentile(v, 75))) if v.size else (math.nan, math.nan)  # noqa: E731
        rows.append(dict(key=spec.key, unit=spec.unit, n_novice=int(a.size), n_expert=int(b.size),
                         novice_median=float(np.median(a)) if a.size else math.nan, novice_iqr=q(a),
                         expert_median=float(np.median(b)) if b.size else math.nan, expert_iqr=q(b),
                         u_statistic=float(u), p_value=float(p),
                         cliffs_delta=cliffs_delta(a, b) if a.size and b.size else math.nan, hedges_g=hedges_g(a, b)))
    adjusted = holm([r["p_value"] for r in rows])
    return tuple(MetricComparison(**r, p_holm=ph, separates=bool(math.isfinite(ph) and ph < ALPHA))
                 for r, ph in zip(rows, adjusted))


def simulated_trial(skill: OperatorSkill, seed: int, design: StackDesign, *, whole_trial: bool = True) -> TraineeMetrics:
    """One operator of ``skill`` (drawn from ``seed``) through the closed loop, scored as the rig scores it."""
    spec, profile = skill_profile(skill, seed, start_depth_mm=WHOLE_TRIAL_START_MM if whole_trial else None)
    params = spec.rig_params(controller=design.params.controller, tissue=design.params.tissue)
    res = simulate(profile.force_at, profile.duration_s, params=params, design=design, seed=seed)
    return compute_trainee_metrics(t=res.t, position_m=res.position_m, force_n=res.force_measured_n, phase=res.phase,
                                   surface_position_m=params.tissue.surface_position_mm / 1e3, task=params.task)


def run_skill_study(
    n: int = 20,
    *,
    seed: int = 0,
    novice: OperatorSkill = NOVICE,
    expert: OperatorSkill = EXPERT,
    controller: str = "qmm-du-rt",
    model: str = "derived",
    rate_hz: float = 200.0,
    whole_trial: bool = True,
    progress: Callable[[float], None] | None = None,
) -> SkillStudy:
    """``n`` trials per skill (operator seeds ``seed * 1000 + i``, the same draws for both groups)."""
    if not (isinstance(n, int) and 2 <= n <= 1000):
        raise ValueError(f"n must be an integer within 2-1000, got {n!r}")
    design = design_stack(RigParams(controller=ControllerParams(name=controller, model=model)), rate_hz=rate_hz)
    groups: dict[str, list[TraineeMetrics]] = {"novice": [], "expert": []}
    total, done = 2 * n, 0
    for name, skill in (("novice", novice), ("expert", expert)):
        for i in range(n):
            groups[name].append(simulated_trial(skill, seed * 1000 + i, design, whole_trial=whole_trial))
            done += 1
            if progress is not None:
                progress(done / total)
    rules = ProficiencyRules()
    th = derive_thresholds([_values(m) for m in groups["expert"] if m.status == "complete"], rules)

    def pass_rate(trials: list[TraineeMetrics]) -> float:
        verdicts = [judge_trial(m.status, _values(m), th).verdict for m in trials]
        return sum(v == "pass" for v in verdicts) / len(verdicts)

    return SkillStudy(n=n, seed=seed, controller=controller, model=model, whole_trial=whole_trial, novice=novice,
                      expert=expert, novice_trials=tuple(groups["novice"]), expert_trials=tuple(groups["expert"]),
                      comparisons=compare(groups["novice"], groups["expert"]),
                      novice_pass_rate=pass_rate(groups["novice"]), expert_pass_rate=pass_rate(groups["expert"]))


def _values(m: TraineeMetrics) -> dict[str, float]:
    return {spec.key: getattr(m, spec.key) for spec in METRICS}


def study_markdown(study: SkillStudy) -> str:
    """The comparison as a Markdown table (docs/ASSESSMENT.md)."""

    def f(v: float) -> str:
        return "–" if not math.isfinite(v) else (f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}")

    def p(v: float) -> str:
        return "–" if not math.isfinite(v) else (f"{v:.1e}" if v < 1e-3 else f"{v:.3f}")

    lines = ["| metric | unit | novice median [IQR] | expert median [IQR] | U | p | p (Holm) | Cliff's δ | Hedges' g | separates |",
             "|---|---|---|---|---|---|---|---|---|---|"]
    for c in study.comparisons:
        lines.append(
            f"| `{c.key}` | {c.unit} | {f(c.novice_median)} [{f(c.novice_iqr[0])}, {f(c.novice_iqr[1])}] (n={c.n_novice}) "
            f"| {f(c.expert_median)} [{f(c.expert_iqr[0])}, {f(c.expert_iqr[1])}] (n={c.n_expert}) | {f(c.u_statistic)} "
            f"| {p(c.p_value)} | {p(c.p_holm)} | {f(c.cliffs_delta)} | {f(c.hedges_g)} | {'**yes**' if c.separates else 'no'} |")
    lines.append("")
    lines.append(f"Trials passing (every safety metric within the thresholds derived from the {study.n} expert trials "
                 f"by the default rule): novices {study.novice_pass_rate:.0%}, experts {study.expert_pass_rate:.0%} "
                 "(in-sample for the experts).")
    return "\n".join(lines)
