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
