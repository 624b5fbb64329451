"""What the benchmarks share: percentiles and writing result files (imported by bench/*.py)."""

from __future__ import annotations

import csv
import math
import os


def pct(xs: list, q: float) -> float:
    """The q-quantile of ``xs`` (nearest rank: the smallest value with at least q of them at or below)."""
    xs = sorted(xs)
    return xs[min(len(xs) - 1, max(0, int(math.ceil(q * len(xs))) - 1))]


def publish(text: str, path: str) -> None:
    """Print ``text`` and write it to ``path`` (folders created)."""
    print(text)
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path, "w") as f:
        f.write(text + "\n")


def write_csv(rows: list[dict], path: str) -> None:
    """One row per dict (the first row's keys are the columns) to ``path`` (folders created)."""
    os.makedirs(os.path.dirname(path) or ".", exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)


def cpu_steal_seconds() -> float | None:
    """The time [s] this machine's CPUs have waited for their hypervisor since boot, summed over CPUs
    (``/proc/stat``'s steal column); None where the OS does not report it. On a virtual machine a
    vCPU that its host deschedules stops every thread on it, SCHED_FIFO or not."""
    try:
        with open("/proc/stat") as f:
            fields = f.readline().split()
    except OSError:
        return None
    if len(fields) < 9 or fields[0] != "cpu":
        return None
    return int(fields[8]) / os.sysconf("SC_CLK_TCK")


def load_average() -> float:
    """The machine's 1-minute load average (0 where the platform has none)."""
    try:
        return os.getloadavg()[0]
    except (AttributeError, OSError):
        return 0.0


def cpu_model(cpuinfo: str = "/proc/cpuinfo") -> str:
    """The CPU's model name, its logical CPU count and whether it has AVX-512, for a timing's report:
    the same code ran 2.0-2.6x faster on one 2-core machine of this project's than on another
    (``docs/NOTES.md`` section 35), so a time is read with the machine it was taken on. Linux's
    ``/proc/cpuinfo``; ``platform.processor()`` elsewhere."""
    names, flags = [], set()
    try:
        with open(cpuinfo) as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() == "model name":
                    names.append(value.strip())
                elif key.strip() == "flags" and not flags:
                    flags = set(value.split())
    except OSError:
        pass
    if not names:
        import platform
        return f"{platform.processor() or platform.machine() or 'unknown CPU'}, {os.cpu_count()} CPUs"
    return f"{names[0]}, {len(names)} CPUs" + (", AVX-512" if "avx512f" in flags else "")


# The reference workload's sizes: the flow sampler's products (100 latents, 256 wide, 3 layers, 5 steps)
# and a sweep of 64 MB, about the float64 check's reads
REFERENCE_GEMM = (100, 256, 15)
REFERENCE_SWEEP_FLOATS = 1 << 24


def host_reference(reps: int = 21) -> dict:
    """[ms] the median time of three fixed workloads, so that a timing says how fast the host was while
    it ran: ``gemm``, 15 float32 products of (100, 256) by (256, 256) with a tanh after each (the flow
    sampler's shape, :data:`REFERENCE_GEMM`) in this process's torch threads; ``sweep``, one copy of 64 MB
    (:data:`REFERENCE_SWEEP_FLOATS` float32s); ``python``, 100,000 additions in the interpreter (a
    planning call's many small steps run at its speed). On a shared host the same code ran 1.3-2x
    slower at one hour than at another with no load of its own and no steal (``docs/NOTES.md`` section
    38): these say which of the three slowed with it, where the load average says nothing."""
    import time

    import torch

    n, width, products = REFERENCE_GEMM
    g = torch.Generator().manual_seed(0)
    x = torch.randn(n, width, generator=g)
    w = torch.randn(width, width, generator=g) / width ** 0.5
    src = torch.ones(REFERENCE_SWEEP_FLOATS)
    dst = torch.empty_like(src)

    def gemm():
        y = x
        for _ in range(products):
            y = torch.tanh(y @ w)
        return y

    def python():
        total = 0
        for i in range(100_000):
            total += i
        return total

    out = {}
    for name, fn in (("gemm", gemm), ("sweep", lambda: dst.copy_(src)), ("python", python)):
        fn()  # warm
        times = []
        for _ in range(reps):
            t0 = time.perf_counter()
            fn()
            times.append(1e3 * (time.perf_counter() - t0))
        out[name] = sorted(times)[reps // 2]
    return out


def reference_text(before: dict, after: dict) -> str:
    """``host_reference`` before and after a timing, for its note."""
    return (f"host reference (median ms, bench.common.host_reference): GEMM {before['gemm']:.2f} before, "
            f"{after['gemm']:.2f} after; 64 MB sweep {before['sweep']:.2f} before, "
            f"{after['sweep']:.2f} after; Python loop {before['python']:.2f} before, "
            f"{after['python']:.2f} after")


def load_note(before: float, after: float, busy: float = 0.5, reference: tuple | None = None) -> str:
    """A line for a timing's report: the load average before and after it, the CPU (:func:`cpu_model`),
    ``reference`` (``host_reference()`` before and after it, when given), and a warning when the machine
    was busy when it started (another job's load inflates every time on 2 cores)."""
    text = f"load average {before:.2f} before, {after:.2f} after (1 min); CPU {cpu_model()}"
    if reference is not None:
        text += "; " + reference_text(*reference)
    if before >= busy:
        text += (f"; WARNING: the machine was busy (>= {busy}) when the timing started: these are not "
                 "idle times")
    return text
