"""Would the 1 kHz loop gain from its own process? ``python -m sinusim.bench.process_isolation [--seconds 20]``.

Runs the 1 kHz qmm-du-rt case of ``sinusim.bench.run.bench_loop`` four ways, in one
run: in a thread beside the GIL-burst thread (what the server does today),
in a spawned child process while the parent runs the GIL-burst thread (its
own interpreter, so its own GIL), and both again without the bursts; then
the host floor (``sinusim.bench.host_floor``) replayed for the loop's tick. Prints
one JSON object.
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import threading
import time
from typing import Any

from sinusim.bench.host_floor import probe_host, replay_misses
from sinusim.bench.run import bench_loop, gil_hog

#: Time the child needs to design its stack before the parent's bursts start [s].
CHILD_DESIGN_S = 3.0


def _child(queue: Any, duration_s: float) -> None:
    queue.put(bench_loop(1000.0, "qmm-du-rt", duration_s, gil_bursts=False))


def loop_in_child(duration_s: float, *, parent_bursts: bool) -> dict[str, Any]:
    """``bench_loop`` at 1 kHz in a spawned process, optionally with the GIL-burst thread in this one."""
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    proc = ctx.Process(target=_child, args=(queue, duration_s))
    proc.start()
    stop = threading.Event()
    hog = threading.Thread(target=gil_hog, args=(stop,), daemon=True) if parent_bursts else None
    if hog is not None:
        time.sleep(CHILD_DESIGN_S)
        hog.start()
    try:
        return queue.get()
    finally:
        stop.set()
        proc.join()
        if hog is not None:
            hog.join()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=20.0, help="Duration of each case [s].")
    dur = ap.parse_args().seconds
    cases = {
        "thread, GIL bursts in the process": lambda: bench_loop(1000.0, "qmm-du-rt", dur, gil_bursts=True),
        "own process, GIL bursts in the parent": lambda: loop_in_child(dur, parent_bursts=True),
        "thread, no bursts": lambda: bench_loop(1000.0, "qmm-du-rt", dur, gil_bursts=False),
        "own process, no bursts": lambda: loop_in_child(dur, parent_bursts=False),
    }
    out: dict[str, Any] = {"seconds": dur, "cases": {}}
    for name, fn in cases.items():
        r = fn()
        out["cases"][name] = {k: r[k] for k in ("ticks", "deadline_misses", "miss_percent", "period_error_p99_ms",
                                                 "compute_p50_ms", "compute_p99_ms", "priority")}
    compute = out["cases"]["thread, no bursts"]["compute_p50_ms"]
    out["host_floor"] = replay_misses(probe_host(duration_s=dur / 2), rate_hz=1000.0, compute_ms=compute)
    print(json.dumps(out, indent=1))


if __name__ == "__main__":
    main()
