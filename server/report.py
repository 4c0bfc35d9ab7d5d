"""The reproduction report: runs the Section 4 experiments and writes PNG figures and report.md.

Simulations run in worker processes (one per core); each run's traces are
cached as ``runs/<profile>_<controller>_<model>.npz`` in the output folder,
so a report can be rewritten without re-simulating (``reuse=True``).
"""

from __future__ import annotations

import json
import re
import zlib
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from sinusim.controller import paper  # noqa: E402
from sinusim.controller.assessment.metrics import compute_metrics  # noqa: E402
from sinusim.controller.simulation.profiles import SHIPPED_PROFILES  # noqa: E402
from sinusim.controller.simulation.reproduction import (  # noqa: E402
    BenefitRow,
    IdentificationRow,
    observer_step_experiment,
    switch_jumps,
)

TRACE_KEYS = ("t", "position_m", "reference_m", "force_measured_n", "u_n", "u_requested_n", "region",
              "tissue_force_n", "solve_ms", "cost_bound")


def split_model(model: str) -> tuple[str, str]:
    """``MODEL[@PLANT]``: the controller's model set and the true plant (default derived)."""
    name, _, plant = model.partition("@")
    return name, plant or "derived"


def split_controller(controller: str) -> tuple[str, str]:
    """``NAME[:paper]``: the controller and its formulation (``:paper``: the paper's, else offset-free)."""
    name, _, form = controller.partition(":")
    return name, form or "offset-free"


def profile_key(profile: str) -> str:
    """A profile as a file-name part: a shipped name as is, a CSV path as its stem and a hash of the path.

    A path must not be joined as it is: an absolute one would replace the output folder.
    """
    if profile in SHIPPED_PROFILES:
        return profile
    stem = re.sub(r"[^A-Za-z0-9_.-]", "_", Path(profile).stem)[:40] or "profile"
    return f"{stem}-{zlib.crc32(str(Path(profile).resolve()).encode()):08x}"


def run_path(runs_dir: Path, profile: str, controller: str, model: str, rate_hz: float) -> Path:
    """The cache file of one run: every input that changes the run is in its name (so --reuse cannot mix rates)."""
    return runs_dir / f"{profile_key(profile)}_{controller}_{model}_{rate_hz:g}hz.npz"


def _run_one(profile: str, controller: str, model: str, rate_hz: float, out: str) -> str:
    """Worker: simulate one run and cache its traces (returns the cache path)."""
    from sinusim.controller.simulation.closed_loop import simulate
    from sinusim.controller.simulation.profiles import load_profile, rig_params_for

    prof = load_profile(profile)
    name, plant = split_model(model)
    ctl, formulation = split_controller(controller)
    params = rig_params_for(profile, controller=ctl, model=name, formulation=formulation)
    res = simulate(prof.force_at, prof.duration_s, params=params, rate_hz=rate_hz, plant=plant)
    path = run_path(Path(out), profile, controller, model, rate_hz)
    np.savez_compressed(
        path,
        **{k: getattr(res, k) for k in TRACE_KEYS},
        phase=np.array(res.phase),
        status=np.array(res.status),
        meta=np.array(json.dumps({"controller": controller, "model": model, "rate_hz": res.rate_hz,
                                  "u_max": res.u_max_n, "profile": profile})),
    )
    return str(path)


def _load(path: Path) -> dict:
    d = np.load(path, allow_pickle=False)
    run = {k: d[k] for k in d.files}
    run["meta"] = json.loads(str(d["meta"]))
    return run


def _metrics(run: dict) -> dict:
    m = run["meta"]
    return compute_metrics(
        t=run["t"], position_m=run["position_m"], reference_m=run["reference_m"], force_n=run["force_measured_n"],
        u_n=run["u_n"], u_requested_n=run["u_requested_n"], phase=[str(p) for p in run["phase"]],
        solve_ms=run["solve_ms"], status=[str(s) for s in run["status"]], u_max=m["u_max"],
        controller=m["controller"], model=m["model"], rate_hz=m["rate_hz"],
    ).to_dict()


def run_all(
    out: Path,
    *,
    profiles: Sequence[str],
    controllers: Sequence[str],
    models: Sequence[str],
    rate_hz: float = 200.0,
    reuse: bool = False,
    jobs: int | None = None,
    progress: Callable[[int, int, str], None] | None = None,
) -> dict[tuple[str, str, str], dict]:
    """Simulate every (profile, controller, model) and return the loaded runs."""
    runs_dir = out / "runs"
    runs_dir.mkdir(parents=True, exist_ok=True)
    todo = [(p, c, m) for p in profiles for c in controllers for m in models]
    need = [k for k in todo if not (reuse and run_path(runs_dir, *k, rate_hz).exists())]
    done = len(todo) - len(need)
    if progress:
        progress(done, len(todo), "cached")
    with ProcessPoolExecutor(max_workers=jobs or min(2, os.cpu_count() or 1)) as pool:
        futs = {pool.submit(_run_one, p, c, m, rate_hz, str(runs_dir)): (p, c, m) for p, c, m in need}
        for fut in as_completed(futs):
            fut.result()
            done += 1
            if progress:
                progress(done, len(todo), "/".join(futs[fut]))
    return {k: _load(run_path(runs_dir, *k, rate_hz)) for k in todo}


def _fig_observer(out: Path) -> dict:
    exp = observer_step_experiment(model="paper")
    fig, ax = plt.subplots(2, 1, figsize=(7, 5), sharex=True)
    ax[0].plot(exp.t, exp.y, "k", lw=2, label="plant output y")
    for name, est in exp.estimates.items():
        if np.all(np.abs(est) < 10 * np.max(np.abs(exp.y))):
            ax[0].plot(exp.t, est, "--", label=f"estimate, {name}")
        ax[1].semilogy(exp.t, np.abs(est - exp.y) + 1e-18, label=name)
    ax[0].set_ylabel("y (paper units)")
    ax[0].legend(fontsize=7)
    ax[0].set_title("Figs. 6-7: 5 N step, x(0) = [0 0 0.001], x_hat(0) = [0 0 0.0015] (paper set)")
    ax[1].set_ylabel("|y - y_hat|")
    ax[1].set_xlabel("t [s]")
    ax[1].set_ylim(1e-18, 1e3)
    ax[1].legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "fig6_7_observer.png", dpi=110)
    plt.close(fig)
    switches = int(np.sum(np.diff(exp.region) != 0))
    return {"rho": exp.rho, "spectral_radius": exp.spectral_radius, "switches": switches,
            "final_error": {k: float(abs(v[-1] - exp.y[-1])) for k, v in exp.estimates.items()}}


def _fig_tracking(out: Path, profile: str, runs: dict[str, dict]) -> None:
    fig, ax = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    first = next(iter(runs.values()))
    ax[0].plot(first["t"], first["reference_m"] * 1e3, "k", lw=2, label="reference r (virtual tool)")
    for label, run in runs.items():
        ax[0].plot(run["t"], run["position_m"] * 1e3, "--", lw=1, label=label)
        ax[1].plot(run["t"], (run["position_m"] - run["reference_m"]) * 1e3, lw=0.8, label=label)
    for b in paper.REGION_BOUNDS_M:
        ax[0].axhline(b * 1e3, color="grey", lw=0.5, ls=":")
    ax[0].set_ylabel("displacement [mm]")
    ax[0].legend(fontsize=7)
    ax[0].set_title(f"Fig. 9 analogue: displacement tracking, profile '{profile}'")
    ax[1].set_ylabel("error y - r [mm]")
    ax[1].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(out / f"fig9_tracking_{profile_key(profile)}.png", dpi=110)
    plt.close(fig)


def _fig_impedance(out: Path, profile: str, runs: dict[str, dict]) -> None:
    fig, ax = plt.subplots(figsize=(6.5, 4.5))
    first = next(iter(runs.values()))
    ax.plot(first["reference_m"] * 1e3, first["tissue_force_n"], "k", lw=2, label="desired: tissue law at r")
    for label, run in runs.items():
        ax.plot(run["position_m"] * 1e3, run["force_measured_n"], lw=0.8, label=f"felt: measured force vs y, {label}")
    ax.set_xlabel("displacement [mm]")
    ax.set_ylabel("force [N]")
    ax.set_title(f"Fig. 10 analogue: force-displacement, profile '{profile}'")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / f"fig10_impedance_{profile_key(profile)}.png", dpi=110)
    plt.close(fig)


BENEFIT_FILE = "calibration_benefit.md"
_BENEFIT_BEGIN, _BENEFIT_END = "<!-- calibration-benefit -->", "<!-- /calibration-benefit -->"


def benefit_markdown(rows: Sequence[BenefitRow], sweep: Sequence[IdentificationRow], *, command: str,
                     controller: str, calibration_s: float) -> str:
    """The calibration section of report.md: identification accuracy, then the tracking benefit."""
    conv = [r for r in sweep if r.converged]
    wrong_flagged = sum(not r.converged and r.max_error_percent > 5.0 for r in sweep)
    lines = [_BENEFIT_BEGIN, "## Per-trainee arm calibration", "",
             f"Generated by `{command}`.", "",
             "### Identification accuracy", "",
             f"Table 3 and {len(sweep) - 1} arms with every parameter 30 % off it, each calibrated once in the "
             f"simulator ({calibration_s:g} s multisine, 1.5 N peak, 5 mN force noise, 1 um position noise). "
             f"{len(conv)} of {len(sweep)} converged; their largest parameter error is "
             f"{max((r.max_error_percent for r in conv), default=float('nan')):.1f} %. The others are reported as "
             f"ambiguous or imprecise ({wrong_flagged} of them are more than 5 % off), so the workflow does not apply "
             "them (docs/REPRODUCTION.md, D14).", "",
             "| arm factors (m, k1, k2, b1, b2) | converged | ambiguity | max relative std % | max param error % | fit % |",
             "|---|---|---|---|---|---|"]
    for r in sweep:
        lines.append(f"| {', '.join(f'{f:g}' for f in r.arm_factors)} | {'yes' if r.converged else 'no'} | "
                     f"{r.ambiguity:.2f} | {_pct(r.max_relative_std)} | {r.max_error_percent:.1f} | "
                     f"{r.fit_percent:.2f} |")
    lines += ["", "### Tracking benefit", "",
             f"Each arm is calibrated as above, then each profile is tracked by {controller} at 200 Hz designed for the mean arm (Table 3), for the identified arm and for the "
             "true arm. The true plant always has the true arm. RMSD = 100 RMS(y - r) / (max r - min r).", "",
             "| arm factors (m, k1, k2, b1, b2) | converged | ambiguity | max param error % | profile | RMSD mean arm % "
             "| RMSD identified % | RMSD true arm % |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {', '.join(f'{f:g}' for f in r.arm_factors)} | {'yes' if r.converged else 'no'} | "
                     f"{r.ambiguity:.2f} | {r.max_error_percent:.1f} | {r.profile} | {r.rmsd_mean_arm_percent:.3f} | "
                     f"{r.rmsd_identified_percent:.3f} | {r.rmsd_true_arm_percent:.3f} |")
    def means(sel: Sequence[BenefitRow]) -> str:
        if not sel:
            return "no runs"
        m = [float(np.mean([getattr(r, k) for r in sel])) for k in
             ("rmsd_mean_arm_percent", "rmsd_identified_percent", "rmsd_true_arm_percent")]
        better = sum(r.rmsd_identified_percent < r.rmsd_mean_arm_percent for r in sel)
        return (f"mean arm {m[0]:.3f} %, identified {m[1]:.3f} %, true arm {m[2]:.3f} % "
                f"(identified better in {better} of {len(sel)})")

    converged = [r for r in rows if r.converged]
    workflow = float(np.mean([r.rmsd_identified_percent if r.converged else r.rmsd_mean_arm_percent for r in rows]))
    arms = {r.arm_factors: r for r in rows}
    lines += ["", f"Mean RMSD over all {len(rows)} runs: {means(rows)}; over the {len(converged)} runs whose "
              f"calibration converged: {means(converged)}. The workflow, which applies only converged estimates "
              f"({sum(r.converged for r in arms.values())} of {len(arms)} arms), gives {workflow:.3f} % against "
              f"{float(np.mean([r.rmsd_mean_arm_percent for r in rows])):.3f} % with the mean arm throughout.",
              _BENEFIT_END]
    return "\n".join(lines) + "\n"


def _pct(fraction: float) -> str:
    """A relative std in %, '> 1000' when the fit leaves the parameter undetermined."""
    return f"{100 * fraction:.1f}" if fraction <= 10 else "> 1000"


def put_benefit_section(out: Path, markdown: str) -> Path:
    """Save the section and put it into ``out/report.md`` (replacing an older one, or appended)."""
    (out / BENEFIT_FILE).write_text(markdown)
    report = out / "report.md"
    text = report.read_text() if report.exists() else "# SinuSim reproduction report\n"
    if _BENEFIT_BEGIN in text and _BENEFIT_END in text:
        head, rest = text.split(_BENEFIT_BEGIN, 1)
        text = head + markdown.rstrip("\n") + rest.split(_BENEFIT_END, 1)[1]
    else:
        text = text.rstrip("\n") + "\n\n" + markdown
    report.write_text(text)
    return report


def _fmt(v: object, nd: int = 2) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.{nd}f}"
    return str(v)


def write_report(out: Path, runs: dict[tuple[str, str, str], dict], *, profiles: Sequence[str],
                 controllers: Sequence[str], models: Sequence[str], extra_sections: Sequence[str] = ()) -> Path:
    """Figures and report.md from loaded runs."""
    obs = _fig_observer(out)
    metrics = {k: _metrics(v) for k, v in runs.items()}
    for p in profiles:
        sel = {f"{c} ({m})": runs[(p, c, m)] for c in controllers for m in models if c in ("qmm-du", "qmm-du-ipm", "qmm-du-ipm:paper", "pd") or len(controllers) <= 2}
        _fig_tracking(out, p, sel)
        _fig_impedance(out, p, {k: v for k, v in sel.items() if k.startswith("qmm-du")} or sel)
    lines = ["# SinuSim reproduction report", "",
             "Generated by `sinusim reproduce`. Every run says which model set the controller used; "
             "the true plant is the continuous derived model (eq 3 + eq 33) with the profile's arm, "
             "except in rows whose model ends in `@paper` (`paper@paper`, `derived@paper`), where it is the "
             "continuous equivalent of eqs (35)-(37).", "",
             "## Section 4.1: robust observer (Figs. 6-7)", "",
             "![observer](fig6_7_observer.png)", "",
             f"Decay rate rho = {obs['rho']:.4f} (sqrt(0.7)); region switches during the step: {obs['switches']}.", "",
             "| gain | spectral radius per region | final error |", "|---|---|---|"]
    for k, v in obs["spectral_radius"].items():
        lines.append(f"| {k} | {', '.join(f'{r:.3f}' for r in v)} | {obs['final_error'][k]:.2e} |")
    lines += ["", "## Table 4 analogue: tracking RMSD [%] (rmsd = 100 RMS(y - r) / (max r - min r))", "",
              "Paper, simulation: " + ", ".join(f"{v}" for v in paper.TABLE4_RMSD_SIMULATION_PERCENT)
              + " %; experiment: " + ", ".join(f"{v}" for v in paper.TABLE4_RMSD_EXPERIMENT_PERCENT) + " %.", "",
              "| controller | model | " + " | ".join(profiles) + " |", "|---|---|" + "---|" * len(profiles)]
    for c in controllers:
        for m in models:
            lines.append(f"| {c} | {m} | " + " | ".join(_fmt(metrics[(p, c, m)]["rmsd_percent"], 3) for p in profiles) + " |")
    lines += ["", "## All metrics", "",
              "| profile | controller | model | rmsd % | max abs u N | violations | fallbacks | fracture t s | fracture F N | plunge mm | peak F N | solve ms med / p99 |",
              "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for (p, c, m), v in metrics.items():
        lines.append(
            f"| {p} | {c} | {m} | {_fmt(v['rmsd_percent'], 3)} | {_fmt(v['max_abs_u'])} | {v['constraint_violations']} | "
            f"{v['fallbacks']} | {_fmt(v['fracture_time_s'])} | {_fmt(v['fracture_force_n'])} | {_fmt(v['plunge_depth_mm'])} | "
            f"{_fmt(v['peak_force_n'])} | {_fmt(v['solve_ms_median'])} / {_fmt(v['solve_ms_p99'])} |")
    lines += ["", "## Effect of the delta-u cost at region switches (window +/- 50 ms)", "",
              "| profile | controller | model | switches | max abs delta-u N | mean total variation N |", "|---|---|---|---|---|---|"]
    for (p, c, m), run in runs.items():
        if c in ("qmm-du", "qmm-u"):
            sj = switch_jumps(run["u_n"], run["region"], ts=1.0 / run["meta"]["rate_hz"])
            lines.append(f"| {p} | {c} | {m} | {sj.switches} | {_fmt(sj.max_abs_du_n, 3)} | {_fmt(sj.mean_total_variation_n, 3)} |")
    lines += ["", "## Figures", ""]
    for p in profiles:
        lines += [f"![tracking {p}](fig9_tracking_{profile_key(p)}.png)", "",
                  f"![impedance {p}](fig10_impedance_{profile_key(p)}.png)", ""]
    lines += list(extra_sections)
    if (out / BENEFIT_FILE).exists():  # written by `sinusim calibrate-arm --benefit`; kept across reproductions
        lines += ["", (out / BENEFIT_FILE).read_text()]
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    (out / "metrics.json").write_text(json.dumps({"/".join(k): v for k, v in metrics.items()}, indent=1))
    return path
