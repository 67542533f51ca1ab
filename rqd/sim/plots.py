"""Scenario plots a reader of the paper recognises (PNG, matplotlib's Agg backend).

:func:`write_plots` draws what a run has data for: ``attitude.png`` (roll and pitch command
vs the flight controller's attitude under the scripted pilot, the paper's Fig. 10 a/b),
``trajectory.png`` (the rolled track vs the reference in plan view with the world's boxes,
Fig. 10 c), ``transitions.png`` (theta(t) through each transition against its target) and
``energy.png`` (W/kg and J/(m kg), the paper's Table 1 beside ours). Units on every axis.
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.patches import Polygon

DPI = 110
PAD = 1.0  # s of context around a transition


def _save(fig: Any, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def plot_attitude(result: Any, path: Path) -> Path | None:
    """Fig. 10 a/b: commanded vs measured roll and pitch [rad] while hand-flown."""
    tr = result.trace
    t = tr.get("pilot_t") or []
    if len(t) < 2:
        return None
    f = result.figures
    # the paper's Fig. 10 a/b bars apply where the scenario judges them (experiment 1)
    fig10 = any(str(c.get("metric", "")).startswith("pilot_") and "error" in str(c["metric"])
                for c in getattr(result, "criteria", []) or [])
    top = max([0.3, *(abs(x) for k in ("roll_cmd", "pitch_cmd", "roll_fc", "pitch_fc")
                      for x in tr.get(k, []) if math.isfinite(x))])
    lim = min(1.2 * top, math.pi)
    fig, axes = plt.subplots(2, 1, figsize=(8, 5.5), sharex=True)
    for ax, axis, paper in zip(axes, ("roll", "pitch"), (0.0555, 0.0440), strict=True):
        ax.plot(t, tr[f"{axis}_cmd"], color="tab:red", lw=1.4, label=f"desired {axis}")
        ax.plot(t, tr[f"{axis}_fc"], color="tab:blue", lw=1.0, ls="--",
                label=f"{axis} (flight controller)")
        err = f.get(f"pilot_{axis}_max_error_rad")
        ax.set_ylabel(f"{axis} [rad]")
        ax.set_ylim(-lim, lim)
        ax.grid(alpha=0.3)
        ax.legend(loc="upper right", fontsize=8)
        if isinstance(err, int | float):
            ref = f" (paper {paper} rad)" if fig10 else ""
            ax.set_title(f"{axis}: max tracking error {err:.4f} rad{ref}", fontsize=10)
    axes[-1].set_xlabel("time in Stabilize [s]")
    what = "(cf. paper Fig. 10 a/b)" if fig10 else "(scripted aggressive pilot)"
    fig.suptitle(f"{result.scenario}: hand-flying in Stabilize {what}", fontsize=11)
    return _save(fig, path)


def _segments(modes: list[str], want: str) -> list[tuple[int, int]]:
    """Index ranges [i, j) where the mode (before '/') equals ``want``."""
    out: list[tuple[int, int]] = []
    start: int | None = None
    for i, m in enumerate([*modes, ""]):
        on = m.split("/")[0] == want
        if on and start is None:
            start = i
        elif not on and start is not None:
            out.append((start, i))
            start = None
    return out


def plot_trajectory(result: Any, path: Path, boxes: list[Any] | None = None) -> Path | None:
    """Fig. 10 c: the rolled track (ground truth) vs the reference, plan view [m]."""
    tr = result.trace
    segs = _segments(result.modes, "rolling")
    if not segs or not any(math.isfinite(x) for x in tr.get("ref_x", [])):
        return None
    fig, ax = plt.subplots(figsize=(7, 6))
    if any(m.split("/")[0] in ("flying", "taking_off", "landing") for m in result.modes):
        ax.plot(tr["x"], tr["y"], color="0.45", lw=0.8, ls=":",
                label="whole mission (incl. flight)")
    for k, (i, j) in enumerate(segs):
        ax.plot(tr["ref_x"][i:j], tr["ref_y"][i:j], color="tab:red", lw=2.2, alpha=0.6,
                label="reference" if k == 0 else None)
        ax.plot(tr["x"][i:j], tr["y"][i:j], color="tab:blue", lw=1.0,
                label="rolled (ground truth)" if k == 0 else None)
        ax.plot(tr["x"][i], tr["y"][i], "o", color="tab:green", ms=5,
                label="start" if k == 0 else None)
    for b in boxes or ():
        c, s = math.cos(b.yaw), math.sin(b.yaw)
        hx, hy = b.size[0] / 2, b.size[1] / 2
        pts = [(b.center[0] + c * u - s * v, b.center[1] + s * u + c * v)
               for u, v in ((hx, hy), (-hx, hy), (-hx, -hy), (hx, -hy))]
        ax.add_patch(Polygon(pts, closed=True, color="0.5", alpha=0.5))
    f = result.figures
    bits = []
    if isinstance(f.get("circle_radial_rms_cm"), int | float):
        bits.append(f"radial RMS {f['circle_radial_rms_cm']:.2f} cm, "
                    f"max {f['circle_radial_max_cm']:.2f} cm")
    elif isinstance(f.get("roll_rms_error_cm"), int | float):
        bits.append(f"RMS error {f['roll_rms_error_cm']:.2f} cm")
    if isinstance(f.get("min_wall_clearance_cm"), int | float) and boxes:
        bits.append(f"min clearance {f['min_wall_clearance_cm']:.1f} cm")
    ax.set_title(f"{result.scenario}: rolled track vs reference (cf. Fig. 10 c)"
                 + (f"\n{'; '.join(bits)}" if bits else ""), fontsize=10)
    ax.set_xlabel("x (east) [m]")
    ax.set_ylabel("y (north) [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return _save(fig, path)


def plot_transitions(result: Any, path: Path) -> Path | None:
    """theta(t) [deg] through each transition, with its target (90 up, 0 down)."""
    tr = result.trace
    segs = _segments(result.modes, "transitioning")
    if not segs:
        return None
    n = len(segs)
    fig, axes = plt.subplots(1, n, figsize=(4.2 * n, 3.6), squeeze=False)
    t = tr["t"]
    for ax, (i, j) in zip(axes[0], segs, strict=True):
        t0, t1 = t[i] - PAD, t[j - 1] + PAD
        idx = [k for k in range(len(t)) if t0 <= t[k] <= t1]
        up = "to_roll" in result.modes[i]
        ax.plot([t[k] - t[i] for k in idx], [math.degrees(tr["theta"][k]) for k in idx],
                color="tab:blue", lw=1.5, label="theta (ground truth)")
        ax.axhline(90.0 if up else 0.0, color="tab:red", ls="--", lw=1, label="target")
        ax.axvspan(0.0, t[j - 1] - t[i], color="0.9", zorder=0, label="transitioning")
        ax.set_title(f"{'standing up' if up else 'lying down'} at t = {t[i]:.1f} s",
                     fontsize=10)
        ax.set_xlabel("time since start [s]")
        ax.set_ylabel("theta [deg]")
        ax.set_ylim(-8, 100)
        ax.grid(alpha=0.3)
    axes[0][0].legend(loc="center right", fontsize=8)
    f = result.figures
    od = f.get("transition_overshoot_deg")
    td = f.get("touchdown_rate")
    sub = []
    if isinstance(od, int | float):
        sub.append(f"overshoot {od:.2f} deg")
    if isinstance(td, int | float):
        sub.append(f"touchdown {td:.2f} rad/s")
    fig.suptitle(f"{result.scenario}: transitions ({', '.join(sub)})", fontsize=11)
    return _save(fig, path)


def plot_energy(result: Any, path: Path) -> Path | None:
    """Bars: W/kg and J/(m kg), the paper's Table 1 rows beside ours (log scale)."""
    rows = _energy_rows(result)
    if rows is None:
        return None
    fig, axes = plt.subplots(1, 2, figsize=(11, 4.6))
    colors = ["tab:gray" if r[0].startswith("paper") else
              ("tab:green" if "rolling" in r[0] else "tab:orange") for r in rows]
    for ax, col, unit in zip(axes, (1, 2), ("W/kg", "J/(m kg)"), strict=True):
        _energy_bars(ax, rows, col, unit, colors)
    fig.suptitle(f"{result.scenario}: energy, rolling vs flying (cf. paper Table 1)",
                 fontsize=11)
    return _save(fig, path)


def _energy_rows(result: Any) -> list[tuple[str, Any, Any]] | None:
    """(label, W/kg, J/(m kg)): the paper's Table 1 rows, then ours; None: none of ours."""
    f = result.figures
    paper = (getattr(result, "paper", None) or {}).get("table1") or []
    ours = [("ours: rolling", f.get("rolling_w_per_kg"), f.get("rolling_j_per_m_kg")),
            ("ours: flying (manual)" if f.get("manual_flight_w_per_kg") is not None
             else "ours: flying", f.get("flight_w_per_kg"),
             f.get("flight_j_per_m_kg"))]
    ours = [o for o in ours if isinstance(o[1], int | float)]
    if not ours:
        return None
    rows: list[tuple[str, Any, Any]] = [
        (f"paper: {r['run']}", r.get("w_per_kg"), r.get("j_per_m_kg")) for r in paper]
    return rows + ours


def _energy_bars(ax: Any, rows: list[tuple[str, Any, Any]], col: int, unit: str,
                 colors: list[str]) -> None:
    """One panel of :func:`plot_energy`: column ``col`` of ``rows`` as labelled bars."""
    vals = [float(r[col]) if isinstance(r[col], int | float) else 0.0 for r in rows]
    bars = ax.bar(range(len(rows)), vals, color=colors)
    for b, v in zip(bars, vals, strict=True):
        if v > 0:
            ax.text(b.get_x() + b.get_width() / 2, v * 1.08, f"{v:.1f}", ha="center",
                    fontsize=8)
    ax.set_yscale("log")
    ax.set_xticks(range(len(rows)))
    ax.set_xticklabels([r[0] for r in rows], rotation=30, ha="right", fontsize=8)
    ax.set_ylabel(unit)
    ax.set_title(f"power per kg [{unit}]" if col == 1 else f"energy per metre [{unit}]",
                 fontsize=10)
    ax.grid(alpha=0.3, axis="y")
    top = max(vals) if vals else 1.0
    ax.set_ylim(max(min(v for v in vals if v > 0) / 3, 1e-3) if any(vals) else 0.1,
                top * 3)


def write_plots(out_dir: Path, result: Any, boxes: list[Any] | None = None) -> list[Path]:
    """Every plot the run has data for, as PNG files in ``out_dir``; returns their paths."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    if boxes is None:
        boxes = list(getattr(result, "boxes", ()) or ())
    made = [plot_attitude(result, out_dir / "attitude.png"),
            plot_trajectory(result, out_dir / "trajectory.png", boxes),
            plot_transitions(result, out_dir / "transitions.png"),
            plot_energy(result, out_dir / "energy.png")]
    return [p for p in made if p is not None]
