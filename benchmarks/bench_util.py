"""What the benchmarks share: the machine they ran on, and best-of-N timing."""

from __future__ import annotations

import time
from pathlib import Path


def cpu_model() -> str:
    """The CPU's model name from /proc/cpuinfo ("unknown CPU" where there is none)."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return "unknown CPU"


def best(fn, repeat: int) -> tuple[float, float]:
    """(best wall time, best CPU time of this process) of ``fn()`` over ``repeat`` runs, in
    seconds: on a shared machine the CPU time shows the code's own speed, the wall time what a
    user waits."""
    wall, cpu = [], []
    for _ in range(repeat):
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return min(wall), min(cpu)

