"""``sinusim bench``: solver latency, loop timing and tracking of the controllers, in one run.

Four sections, each compared against a baseline measured in the same run
(the machine is shared and noisy, so only same-run ratios are meaningful):

latency
    Per-step wall time (median, p99, max) of the cvxpy reference (qmm-du),
    the direct Clarabel solve (qmm-du-fast), the interior-point solve
    (qmm-du-ipm) and the 1 kHz law (qmm-du-rt) on one common set of recorded
    closed-loop states; calls are interleaved state by state so that all see
    the same machine load.
host
    The machine's timing floor (``sinusim.bench.host_floor``), before and after the
    loop cases: stalls seen by a thread that only reads the clock, the
    lateness and misses of an ideal loop with no work, and (per loop row)
    the misses those stalls alone cause to a tick of that row's compute time.
loop
    ``sinusim.server.loop.ControlLoop`` driving the simulated rig (``sinusim.devices.sim``)
    through the full ``ControlStack`` at 200 Hz (qmm-du-fast, qmm-du-ipm,
    qmm-du-rt) and 1 kHz (qmm-du-rt), alone and with a thread that holds the
    GIL in 2 ms pure-Python bursts; at 1 kHz also without real-time
    scheduling and with an empty tick.
tracking
    RMSD [% of the reference span] of every controller on the shipped
    profiles (``--quick``: the 'fast' profile only, since the cvxpy
    controllers take ~30 ms per step).
"""

from __future__ import annotations

import gc
import math
import os
import platform
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

from sinusim.bench.host_floor import probe_host, replay_misses
from sinusim.bench.timing import gc_out_of_timing, stats_ms
from sinusim.controller.models.plant import ArmParams
from sinusim.controller.mpc.ipm_qmm import IpmQmmController, design_ipm_qmm
from sinusim.controller.params import ControllerParams, OperatorParams, RigParams
from sinusim.controller.simulation.closed_loop import simulate
from sinusim.controller.simulation.profiles import SHIPPED_PROFILES, load_profile
from sinusim.controller.stack import ControlStack, design_stack

if TYPE_CHECKING:
    from sinusim.server.loop import LoopStats

TRACKING_CONTROLLERS: tuple[str, ...] = ("qmm-du", "qmm-du-fast", "qmm-du-ipm", "qmm-du-rt", "qmm-u", "kothare", "pd")
LATENCY_CONTROLLERS: tuple[str, ...] = ("qmm-du", "qmm-du-fast", "qmm-du-ipm", "qmm-du-rt")
#: The same-run baseline of the IPM's warm start: qmm-du-ipm with every solve from the fixed start.
IPM_COLD = "qmm-du-ipm (cold start)"
#: Controllers also timed as the least of several calls per state (the reference and the fast solve).
MIN_OF_CONTROLLERS: tuple[str, ...] = ("qmm-du", "qmm-du-ipm", IPM_COLD)
#: (rate [Hz], controller) pairs of the loop section.
LOOP_CASES: tuple[tuple[float, str], ...] = (
    (200.0, "qmm-du-fast"), (200.0, "qmm-du-ipm"), (200.0, "qmm-du-rt"), (1000.0, "qmm-du-rt"), (1000.0, "qmm-du-ipm"))
#: The 1 kHz loop's targets (issue 4): deadline misses [%] and period error p99 [ms], under load over 30 s.
LOOP_TARGET_MISS_PERCENT = 0.1
LOOP_TARGET_P99_MS = 0.2
GIL_BURST_S = 0.002
GIL_PAUSE_S = 0.003


@dataclass(frozen=True)
class StepInput:
    """Arguments of one recorded ``controller.step`` call."""

    xi: NDArray[np.float64]
    region: int
    innovation: NDArray[np.float64]
    u_offset_n: float
    tail_bound_n: float
    previous: StepInput | None = None  # the tick before, for controllers that carry state over (warm start)

    def step(self, ctl: Any) -> Any:
        """``ctl.step`` on this input; its MpcStep."""
        return ctl.step(self.xi, self.region, innovation=self.innovation, u_offset_n=self.u_offset_n,
                        tail_bound_n=self.tail_bound_n)


def rig_params(controller: str, profile: str) -> RigParams:
    """Rig parameters of a shipped profile (its arm) with ``controller``."""
    spec = SHIPPED_PROFILES[profile]
    return RigParams(
        controller=ControllerParams(name=controller),  # type: ignore[arg-type]
        operator=OperatorParams(arm=ArmParams().scaled(spec.arm_factors), profile=profile),
    )


def rmsd_percent(y: NDArray[np.float64], r: NDArray[np.float64]) -> float:
    """100 RMS(y - r) / (max r - min r)."""
    return float(100.0 * np.sqrt(np.mean((y - r) ** 2)) / (np.max(r) - np.min(r)))


def record_states(n_states: int, *, profile: str = "fast", controller: str = "qmm-du-rt") -> list[StepInput]:
    """Closed-loop controller inputs of a simulated run, ``n_states`` spread evenly over the profile, each with its predecessor."""
    params = rig_params(controller, profile)
    design = design_stack(params)
    ctl = design.controller
    seen: list[StepInput] = []
    inner = ctl.step

    def recording(xi: NDArray[np.float64], region: int, **kw: Any) -> Any:
        seen.append(StepInput(xi.copy(), region, np.array(kw["innovation"]), kw["u_offset_n"], kw["tail_bound_n"]))
        return inner(xi, region, **kw)

    ctl.step = recording  # type: ignore[method-assign]
    prof = load_profile(profile)
    simulate(prof.force_at, prof.duration_s, params=params, design=design)
    pick = np.linspace(0, len(seen) - 1, min(n_states, len(seen))).astype(int)
    return [replace(seen[i], previous=seen[i - 1] if i > 0 else None) for i in pick]


def bench_latency(states: list[StepInput], *, rt_repeats: int = 20, min_of: int = 3) -> dict[str, Any]:
    """Per-step latency of each controller on the same states, interleaved; ratios to qmm-du.

    As in the control loop (``sinusim.server.loop``), the garbage collector is kept
    out of the timed calls: the heap is frozen, automatic collection is off
    and generation 0 is collected between states, untimed. For the
    controllers of :data:`MIN_OF_CONTROLLERS`, each state is also solved
    ``min_of`` - 1 more times after the interleaved call, and the least of
    the ``min_of`` times is kept (``per_state_min``): a host stall seldom
    hits every one of them, so its p99 is the solve's own tail. Before each
    timed call the controller steps, untimed, through the state's
    predecessor, as in the loop (the IPM's warm start starts from it).
    """
    ctls = {name: design_stack(rig_params(name, "fast")).controller for name in LATENCY_CONTROLLERS}
    ipm = ctls["qmm-du-ipm"]
    if not isinstance(ipm, IpmQmmController):
        raise TypeError(f"qmm-du-ipm designed a {type(ipm).__name__}")
    ctls[IPM_COLD] = design_ipm_qmm(ipm.tm, ipm.params, warm_start=False)
    times: dict[str, list[float]] = {name: [] for name in ctls}
    least: dict[str, list[float]] = {name: [] for name in MIN_OF_CONTROLLERS}
    fallbacks = dict.fromkeys(ctls, 0)

    def timed(ctl: Any, s: StepInput) -> tuple[float, Any]:
        if s.previous is not None:
            s.previous.step(ctl)
        t0 = time.perf_counter()
        res = s.step(ctl)
        return (time.perf_counter() - t0) * 1e3, res

    with gc_out_of_timing():
        for s in states:
            for name, ctl in ctls.items():
                for _ in range(rt_repeats if name == "qmm-du-rt" else 1):
                    ms, res = timed(ctl, s)
                    times[name].append(ms)
                fallbacks[name] += int(res.fallback)
            for name, kept in least.items():
                kept.append(min([times[name][-1]] + [timed(ctls[name], s)[0] for _ in range(min_of - 1)]))
            gc.collect(0)
    ref = stats_ms(np.array(times["qmm-du"]))
    ref_least = stats_ms(np.array(least["qmm-du"]))
    out: dict[str, Any] = {"states": len(states), "min_of": min_of, "controllers": {}}
    for name, ts in times.items():
        st: dict[str, Any] = stats_ms(np.array(ts))
        st["ratio_median"] = st["median_ms"] / ref["median_ms"]
        st["ratio_p99"] = st["p99_ms"] / ref["p99_ms"]
        st["fallbacks"] = fallbacks[name]
        if name in least:
            st["per_state_min"] = stats_ms(np.array(least[name]))
            st["per_state_min"]["ratio_p99"] = st["per_state_min"]["p99_ms"] / ref_least["p99_ms"]
        out["controllers"][name] = st
    return out


def gil_hog(stop: threading.Event) -> None:
    """Hold the GIL in ~2 ms pure-Python bursts (what a busy web thread does)."""
    while not stop.is_set():
        t_end = time.perf_counter() + GIL_BURST_S
        while time.perf_counter() < t_end:
            pass
        time.sleep(GIL_PAUSE_S)


def _timed_loop(tick: Callable[[int, float], None], rate_hz: float, duration_s: float, *,
                gil_bursts: bool, realtime: bool) -> tuple[LoopStats, str]:
    """``tick`` under ``ControlLoop`` for ``duration_s`` (optionally beside the GIL hog); its stats and priority."""
    from sinusim.server.loop import ControlLoop

    loop = ControlLoop(tick, rate_hz=rate_hz, miss_threshold=10**9, window=int(rate_hz * duration_s) + 16,
                       realtime=realtime)
    stop = threading.Event()
    hog = threading.Thread(target=gil_hog, args=(stop,), daemon=True) if gil_bursts else None
    if hog is not None:
        hog.start()
    loop.start()
    try:
        time.sleep(duration_s)
    finally:
        loop.stop()
        stop.set()
        if hog is not None:
            hog.join()
    return loop.stats(), loop.priority


def _loop_row(st: LoopStats, priority: str, *, rate_hz: float, controller: str, duration_s: float,
              gil_bursts: bool, fallbacks: int) -> dict[str, Any]:
    return {
        "rate_hz": rate_hz,
        "controller": controller,
        "gil_bursts": gil_bursts,
        "priority": priority,
        "duration_s": duration_s,
        "ticks": st.ticks,
        "period_error_p50_ms": st.period_error_p50_ms,
        "period_error_p99_ms": st.period_error_p99_ms,
        "compute_p50_ms": st.compute_p50_ms,
        "compute_p99_ms": st.compute_p99_ms,
        "deadline_misses": st.deadline_misses,
        "miss_percent": 100.0 * st.deadline_misses / max(1, st.ticks),
        "controller_fallbacks": fallbacks,
        "load_avg_1min": os.getloadavg()[0],
    }


def bench_loop(rate_hz: float, controller: str, duration_s: float, *, gil_bursts: bool,
               realtime: bool = True) -> dict[str, Any]:
    """Run the stack on the simulated rig under ``ControlLoop`` for ``duration_s``; its stats."""
    from sinusim.devices.sim import SimRig

    profile = "fast"
    params = rig_params(controller, profile)
    stack = ControlStack(design_stack(params, rate_hz=rate_hz), start_m=params.operator.start_position_m)
    rig = SimRig(params.operator, step_s=1.0 / rate_hz)
    rig.haptic.open()
    rig.sensor.open()
    rig.start_operator(profile)
    fallbacks = [0]

    def tick(_index: int, _t: float) -> None:
        pos = rig.haptic.read().position_m
        out = stack.step(pos, rig.sensor.latest().force_n)
        rig.haptic.command_force(out.u_n)
        fallbacks[0] += out.status.startswith("fallback")

    try:
        st, priority = _timed_loop(tick, rate_hz, duration_s, gil_bursts=gil_bursts, realtime=realtime)
    finally:
        rig.haptic.close()
    return _loop_row(st, priority, rate_hz=rate_hz, controller=controller, duration_s=duration_s,
                     gil_bursts=gil_bursts, fallbacks=fallbacks[0])


def bench_empty_loop(rate_hz: float, duration_s: float, *, gil_bursts: bool) -> dict[str, Any]:
    """``ControlLoop`` with a tick that does nothing: the loop's own timing, without controller or rig."""
    st, priority = _timed_loop(lambda _i, _t: None, rate_hz, duration_s, gil_bursts=gil_bursts, realtime=True)
    return _loop_row(st, priority, rate_hz=rate_hz, controller="(empty tick)", duration_s=duration_s,
                     gil_bursts=gil_bursts, fallbacks=0)


def bench_tracking(profiles: tuple[str, ...], controllers: tuple[str, ...]) -> dict[str, Any]:
    """RMSD, fallbacks and solve time of each controller on each profile at 200 Hz."""
    rows = []
    for profile in profiles:
        prof = load_profile(profile)
        for name in controllers:
            res = simulate(prof.force_at, prof.duration_s, params=rig_params(name, profile))
            rows.append(
                {
                    "profile": profile,
                    "controller": name,
                    "rmsd_percent": rmsd_percent(res.position_m, res.reference_m),
                    "fallbacks": sum(s.startswith("fallback") for s in res.status),
                    "relaxed": sum(s.startswith("relaxed") for s in res.status),
                    "steps": len(res.status),
                    "max_abs_u_n": float(np.max(np.abs(res.u_n))),
                    "solve_median_ms": float(np.median(res.solve_ms)),
                    "solve_p99_ms": float(np.percentile(res.solve_ms, 99)),
                }
            )
    by = {(r["profile"], r["controller"]): r for r in rows}
    for r in rows:
        base = by.get((r["profile"], "qmm-du"))
        r["rmsd_vs_qmm_du"] = r["rmsd_percent"] / base["rmsd_percent"] if base else math.nan
    return {"rate_hz": 200.0, "rows": rows}


def machine() -> dict[str, Any]:
    """nproc, CPU model and Python version of this machine."""
    cpu = "unknown"
    try:
        with open("/proc/cpuinfo") as fh:
            cpu = next((ln.split(":", 1)[1].strip() for ln in fh if ln.startswith("model name")), cpu)
    except OSError:
        pass
    return {"nproc": os.cpu_count(), "cpu": cpu, "python": platform.python_version(), "load_avg": os.getloadavg()}


def _add_floor(out: dict[str, Any]) -> None:
    """Each loop row's ``floor_miss_percent``: the misses the recorded stalls alone cause to a tick of its compute time."""
    for row in out["loop"]:
        replays = [replay_misses(h, rate_hz=row["rate_hz"], compute_ms=row["compute_p50_ms"]) for h in out["host"]]
        row["floor_miss_percent"] = float(np.mean([r["miss_percent"] for r in replays]))


def run_floor(duration_s: float, *, progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """Only this machine's timing floor: the host probe, then an empty-tick loop at 1 kHz, ``duration_s`` each.

    For checking a machine (the rig's, say) before the full benchmark: if the
    empty tick already misses the 1 kHz loop targets, no controller will do
    better on it.
    """
    say = progress if progress is not None else (lambda _msg: None)
    out: dict[str, Any] = {"floor_only": True, "machine": machine()}
    say("host timing floor")
    out["host"] = [probe_host(duration_s=duration_s)]
    say("loop 1000 Hz empty tick")
    out["loop"] = [bench_empty_loop(1000.0, duration_s, gil_bursts=False)]
    _add_floor(out)
    out["verdict"] = [floor_verdict(row) for row in out["loop"]]
    return out


def floor_verdict(row: dict[str, Any]) -> str:
    """One line: does a 1 kHz empty-tick loop row meet the 1 kHz loop targets?"""
    max_miss, max_p99 = LOOP_TARGET_MISS_PERCENT, LOOP_TARGET_P99_MS
    ok = row["miss_percent"] <= max_miss and row["period_error_p99_ms"] <= max_p99
    return (f"{row['rate_hz']:g} Hz: an empty tick misses {row['miss_percent']:.2f} % (target <= {max_miss:g} %), "
            f"period error p99 {row['period_error_p99_ms']:.3f} ms (target <= {max_p99:g} ms): "
            + ("this machine can meet the loop targets" if ok else "this machine cannot meet the loop targets, "
               "whatever the controller"))


def run(*, quick: bool, progress: Callable[[str], None] | None = None) -> dict[str, Any]:
    """All three sections; ``quick``: fewer states, 10 s loops, the 'fast' profile only."""
    say = progress if progress is not None else (lambda _msg: None)
    out: dict[str, Any] = {"quick": quick, "machine": machine()}
    say("recording states")
    states = record_states(100 if quick else 300)
    say("latency")
    out["latency"] = bench_latency(states)
    duration = 10.0 if quick else 30.0
    # The machine's floor, before and after the loop cases: what a loop with no work at all would see.
    out["host"] = []
    say("host timing floor")
    out["host"].append(probe_host(duration_s=duration))
    out["loop"] = []
    for rate, name in LOOP_CASES:
        for gil in (False, True):
            say(f"loop {rate:g} Hz {name} gil={gil}")
            out["loop"].append(bench_loop(rate, name, duration, gil_bursts=gil))
    for gil in (False, True):  # baselines of the same run: no real-time scheduling; no work in the tick
        say(f"loop 1000 Hz qmm-du-rt gil={gil}, niceness only")
        out["loop"].append(bench_loop(1000.0, "qmm-du-rt", duration, gil_bursts=gil, realtime=False))
        say(f"loop 1000 Hz empty tick gil={gil}")
        out["loop"].append(bench_empty_loop(1000.0, duration, gil_bursts=gil))
    say("host timing floor")
    out["host"].append(probe_host(duration_s=duration))
    _add_floor(out)
    profiles = ("fast",) if quick else tuple(SHIPPED_PROFILES)
    say(f"tracking on {', '.join(profiles)}")
    out["tracking"] = bench_tracking(profiles, TRACKING_CONTROLLERS)
    return out


def format_report(res: dict[str, Any]) -> str:
    """Markdown tables of a ``run`` result."""
    m = res["machine"]
    lines = [f"machine: {m['nproc']} x {m['cpu']}, Python {m['python']}, load {m['load_avg']}", ""]
    if "latency" in res:
        lines += _latency_lines(res["latency"])
    lines += _host_lines(res.get("host", [])) + _loop_lines(res["loop"])
    if "tracking" in res:
        lines += _tracking_lines(res["tracking"])
    if "verdict" in res:
        lines += ["", *res["verdict"]]
    return "\n".join(lines)


def _latency_lines(lat: dict[str, Any]) -> list[str]:
    lines = [
        f"### Step latency ({lat['states']} recorded states, interleaved)",
        "",
        "| controller | median ms | p99 ms | max ms | median / qmm-du | p99 / qmm-du | fallbacks |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, s in lat["controllers"].items():
        lines.append(
            f"| {name} | {s['median_ms']:.4f} | {s['p99_ms']:.4f} | {s['max_ms']:.3f} | {s['ratio_median']:.4f} "
            f"| {s['ratio_p99']:.4f} | {s['fallbacks']} |"
        )
    mins = {name: s["per_state_min"] for name, s in lat["controllers"].items() if "per_state_min" in s}
    if mins:
        lines += ["", f"Least of {lat.get('min_of', 3)} calls per state (host stalls mostly filtered out):", "",
                  "| controller | median ms | p99 ms | max ms | p99 / qmm-du |", "|---|---|---|---|---|"]
        lines += [f"| {name} | {m['median_ms']:.4f} | {m['p99_ms']:.4f} | {m['max_ms']:.3f} | {m['ratio_p99']:.4f} |"
                  for name, m in mins.items()]
    return lines


def _host_lines(hosts: list[dict[str, Any]]) -> list[str]:
    lines = [
        "",
        "### Host timing floor (a thread at the loop's priority spinning on the clock, no work)",
        "",
        ("| when | priority | s | stalls > 0.2 / 1 / 5 ms | max stall ms | time stalled % | of it charged as CPU % "
         "| rate Hz | deadlines | lateness p50 ms | p99 ms | floor misses (%) |"),
        "|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for when, h in zip(("before the loop cases", "after"), hosts, strict=False):
        st = h["stalls"]
        for r in h["rates"]:
            lines.append(
                f"| {when} | {h['priority']} | {h['spun_s']:.0f} "
                f"| {st['over_0.2_ms']} / {st['over_1_ms']} / {st['over_5_ms']} | {h['max_stall_ms']:.1f} "
                f"| {h['stalled_percent']:.2f} | {h.get('stall_charged_as_cpu_percent', math.nan):.0f} | {r['rate_hz']:g} | {r['deadlines']} | {r['lateness_p50_ms']:.3f} "
                f"| {r['lateness_p99_ms']:.3f} | {r['floor_misses']} ({r['floor_miss_percent']:.2f}) |"
            )
    return lines


def _loop_lines(rows: list[dict[str, Any]]) -> list[str]:
    lines = [
        "",
        "### Control loop (ControlLoop + ControlStack + SimRig)",
        "",
        ("| rate Hz | controller | GIL bursts | priority | s | ticks | period err p50 ms | p99 ms | compute p50 ms "
         "| p99 ms | misses (%) | host floor % | load |"),
        "|---|---|---|---|---|---|---|---|---|---|---|---|---|",
    ]
    for r in rows:
        lines.append(
            f"| {r['rate_hz']:g} | {r['controller']} | {'yes' if r['gil_bursts'] else 'no'} | {r.get('priority', '-')} "
            f"| {r['duration_s']:g} | {r['ticks']} "
            f"| {r['period_error_p50_ms']:.3f} | {r['period_error_p99_ms']:.3f} | {r['compute_p50_ms']:.3f} "
            f"| {r['compute_p99_ms']:.3f} | {r['deadline_misses']} ({r['miss_percent']:.1f}) "
            f"| {r.get('floor_miss_percent', math.nan):.2f} | {r.get('load_avg_1min', math.nan):.1f} |"
        )
    return lines


def _tracking_lines(tracking: dict[str, Any]) -> list[str]:
    lines = [
        "",
        "### Tracking at 200 Hz",
        "",
        "| profile | controller | RMSD % | / qmm-du | fallbacks (relaxed) / steps | max abs u N | solve median ms | p99 ms |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for r in tracking["rows"]:
        lines.append(
            f"| {r['profile']} | {r['controller']} | {r['rmsd_percent']:.3f} | {r['rmsd_vs_qmm_du']:.3f} "
            f"| {r['fallbacks']} ({r.get('relaxed', 0)}) / {r['steps']} | {r['max_abs_u_n']:.2f} | {r['solve_median_ms']:.3f} | {r['solve_p99_ms']:.3f} |"
        )
    return lines
