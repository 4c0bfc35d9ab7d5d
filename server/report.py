"""The reproduction report: runs the Section 4 experiments and writes PNG figures and report.md.

Simulations run in worker processes (one per core); each run's traces are
cached as ``runs/<profile>_<controller>_<model>.npz`` in the output folder,
so a report can be rewritten without re-simulating (``reuse=True``).
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from controller import paper  # noqa: E402
from controller.metrics import compute_metrics  # noqa: E402
from controller.reproduction import observer_step_experiment, switch_jumps  # noqa: E402

TRACE_KEYS = ("t", "position_m", "reference_m", "force_measured_n", "u_n", "u_requested_n", "region",
              "tissue_force_n", "solve_ms", "cost_bound")


def split_model(model: str) -> tuple[str, str]:
    """``MODEL[@PLANT]``: the controller's model set and the true plant (default derived)."""
    name, _, plant = model.partition("@")
    return name, plant or "derived"


def _run_one(profile: str, controller: str, model: str, rate_hz: float, out: str) -> str:
    """Worker: simulate one run and cache its traces (returns the cache path)."""
    from controller.profiles import load_profile
    from controller.simulation import simulate
    from server.commands.simulate import rig_params_for

    prof = load_profile(profile)
    name, plant = split_model(model)
    params = rig_params_for(profile, controller=controller, model=name)
    res = simulate(prof.force_at, prof.duration_s, params=params, rate_hz=rate_hz, plant=plant)
    path = Path(out) / f"{profile}_{controller}_{model}.npz"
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
    need = [k for k in todo if not (reuse and (runs_dir / f"{k[0]}_{k[1]}_{k[2]}.npz").exists())]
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
    return {k: _load(runs_dir / f"{k[0]}_{k[1]}_{k[2]}.npz") for k in todo}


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
    fig.savefig(out / f"fig9_tracking_{profile}.png", dpi=110)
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
    fig.savefig(out / f"fig10_impedance_{profile}.png", dpi=110)
    plt.close(fig)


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
        sel = {f"{c} ({m})": runs[(p, c, m)] for c in controllers for m in models if c in ("qmm-du", "pd") or len(controllers) <= 2}
        _fig_tracking(out, p, sel)
        _fig_impedance(out, p, {k: v for k, v in sel.items() if k.startswith("qmm-du")} or sel)
    lines = ["# SinuSim reproduction report", "",
             "Generated by `sinusim reproduce`. Every run says which model set the controller used; "
             "the true plant is the continuous derived model (eq 3 + eq 33) with the profile's arm, "
             "except in `paper@paper` rows, where it is the continuous equivalent of eqs (35)-(37).", "",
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
        lines += [f"![tracking {p}](fig9_tracking_{p}.png)", "", f"![impedance {p}](fig10_impedance_{p}.png)", ""]
    lines += list(extra_sections)
    path = out / "report.md"
    path.write_text("\n".join(lines) + "\n")
    (out / "metrics.json").write_text(json.dumps({"/".join(k): v for k, v in metrics.items()}, indent=1))
    return path
