"""Robust figures for benchmarks on a shared, noisy machine: medians, p99 outside host
stalls, and stall counts kept apart."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any


@dataclass(frozen=True)
class Summary:
    """Distribution of a sample [same unit as the input]."""

    n: int
    median: float
    p99: float
    max: float
    stalls: int

    def as_dict(self, scale: float = 1.0) -> dict[str, Any]:
        """The figures multiplied by ``scale`` (e.g. 1e6 for microseconds)."""
        d = asdict(self)
        for k in ("median", "p99", "max"):
            d[k] = d[k] * scale
        return d


def summarize(xs: Sequence[float], stall: float = float("inf")) -> Summary:
    """Median and p99 of the values below ``stall``; values at or above it are counted apart."""
    keep = sorted(x for x in xs if x < stall)
    stalls = len(xs) - len(keep)
    if not keep:
        return Summary(len(xs), float("nan"), float("nan"), max(xs, default=float("nan")), stalls)
    return Summary(len(xs), keep[len(keep) // 2], keep[min(len(keep) - 1, int(len(keep) * 0.99))],
                   max(xs), stalls)


def table(rows: list[list[str]]) -> str:
    """Plain-text table, first row the header."""
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) for c, w in zip(r, widths, strict=True)) for r in rows]
    lines.insert(1, "  ".join("-" * w for w in widths))
    return "\n".join(lines)
