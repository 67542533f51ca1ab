"""What a scenario run measures, from the daemon's state messages and the plant's ground
truth (:func:`rqd.fakes.truth_sample`), both sampled at the state rate. The same code serves
fast runs (truth read off the plant in-process) and real-time runs (truth over Zenoh).

Figures (keys of :meth:`Metrics.figures`): steps_completed_fraction, failsafes, transitions,
transition_overshoot_deg (largest angle past the target, any transition), touchdown_rate
(pivot rate just before reaching flat when lying down [rad/s]), pivot_violations (the pivot
lifted or slid during a transition), tip_overs, collisions, roll_rms_error_cm and
roll_max_error_cm (true position vs the rolling reference while tracking, after 2 s of
tracking), rolling_power_w (mean electrical power while rolling), rolling_j_per_m,
flight_power_w, max_altitude_m.
"""

from __future__ import annotations

import math
from typing import Any

from rqd.config import Config
from rqd.scenario import Scenario, ScriptRunner

HALF_PI = math.pi / 2
SETTLE = 2.0  # s of tracking before the error counts


class Metrics:
    """Collects a run's figures."""

    def __init__(self, cfg: Config, sc: Scenario) -> None:
        self.cfg = cfg
        self.sc = sc
        self.trace: dict[str, list[float]] = {k: [] for k in (
            "t", "x", "y", "z", "ref_x", "ref_y", "theta", "roll", "pitch", "power")}
        self.modes: list[str] = []
        self._track_since: float | None = None
        self._err2 = 0.0
        self._errn = 0
        self._errmax = 0.0
        self._overshoot = 0.0
        self._dir: str | None = None
        self.transitions = 0
        self.touchdown_rates: list[float] = []
        self.pivot_violations = 0
        self.tip_overs = 0
        self.collisions = 0
        self._energy: dict[str, float] = {"rolling": 0.0, "flying": 0.0}
        self._time: dict[str, float] = {"rolling": 0.0, "flying": 0.0}
        self._roll_d = 0.0
        self._last_t: float | None = None
        self._last_xy: tuple[float, float] | None = None
        self._theta_rate = 0.0
        self.max_alt = 0.0
        self.ready_at: float | None = None
        """When the links came up; failsafes before that are the start-up's, not the run's."""

    def on_sample(self, t: float, s: dict[str, Any], truth: dict[str, Any]) -> None:
        """One state message with the ground truth of the same moment."""
        p = truth["position"]
        mode, sub = str(s.get("mode")), str(s.get("substate"))
        ref = s.get("reference") or {}
        rp = ref.get("position") if ref.get("kind") == "path" else None
        tr = self.trace
        tr["t"].append(t)
        tr["x"].append(float(p[0]))
        tr["y"].append(float(p[1]))
        tr["z"].append(float(p[2]))
        tr["ref_x"].append(float(rp[0]) if rp else math.nan)
        tr["ref_y"].append(float(rp[1]) if rp else math.nan)
        tr["theta"].append(float(truth["theta"]))
        att = s.get("attitude") or [math.nan] * 3
        tr["roll"].append(att[0])
        tr["pitch"].append(att[1])
        tr["power"].append(float(truth["power"]))
        self.modes.append(f"{mode}/{sub}")
        self.max_alt = max(self.max_alt, float(p[2]))
        # rolling tracking error
        if mode == "rolling" and sub == "tracking" and rp:
            if self._track_since is None:
                self._track_since = t
            if t - self._track_since >= SETTLE:
                e = math.hypot(float(p[0]) - rp[0], float(p[1]) - rp[1])
                self._err2 += e * e
                self._errn += 1
                self._errmax = max(self._errmax, e)
        else:
            self._track_since = None
        # transitions
        th = float(truth["theta"])
        if mode == "transitioning":
            d = "up" if sub.startswith("to_roll") else "down"
            if self._dir != d:
                self._dir = d
                self.transitions += 1
            self._overshoot = max(self._overshoot, th - HALF_PI if d == "up" else -th)
        for ev in truth.get("events", ()):
            k = ev["kind"]
            if k in ("lift_off", "slide") and self._dir is not None:
                self.pivot_violations += 1
            elif k == "tip_over" and self._dir != "down":
                # leaving upright on purpose (lying down) is the plant's "back to the face"
                self.tip_overs += 1
            elif k == "collision":
                self.collisions += 1
            elif k == "touch_down" and self._dir == "down":
                self.touchdown_rates.append(abs(self._theta_rate))
        if mode != "transitioning":
            self._dir = None
        self._theta_rate = float(truth["theta_rate"])
        # energy per mode
        dt = 0.0 if self._last_t is None else t - self._last_t
        self._last_t = t
        xy = (float(p[0]), float(p[1]))
        step = math.hypot(xy[0] - self._last_xy[0], xy[1] - self._last_xy[1]) \
            if self._last_xy is not None else 0.0
        self._last_xy = xy
        if mode in self._energy:
            self._energy[mode] += float(truth["power"]) * dt
            self._time[mode] += dt
            if mode == "rolling":
                self._roll_d += step

    def figures(self, runner: ScriptRunner, events: list[dict[str, Any]]) -> dict[str, Any]:
        """Every figure of the run."""
        n = len(self.sc.steps)
        done = sum(1 for r in runner.records if r.reached_at is not None)
        t0 = self.ready_at if self.ready_at is not None else math.inf
        fs = [e for e in events if e.get("kind") == "failsafe" and e.get("level") != "info"
              and e.get("what") != "cleared" and float(e.get("t", 0.0)) >= t0]
        er, tr = self._energy, self._time
        return {
            "steps_completed_fraction": done / n if n else 1.0,
            "failsafes": len(fs),
            "failsafe_kinds": sorted({str(e.get("failsafe")) for e in fs}),
            "transitions": self.transitions,
            "transition_overshoot_deg": math.degrees(self._overshoot),
            "touchdown_rate": max(self.touchdown_rates) if self.touchdown_rates else None,
            "pivot_violations": self.pivot_violations,
            "tip_overs": self.tip_overs,
            "collisions": self.collisions,
            "roll_rms_error_cm": 100 * math.sqrt(self._err2 / self._errn) if self._errn else None,
            "roll_max_error_cm": 100 * self._errmax if self._errn else None,
            "rolling_power_w": er["rolling"] / tr["rolling"] if tr["rolling"] > 0 else None,
            "rolling_j_per_m": er["rolling"] / self._roll_d if self._roll_d > 0.05 else None,
            "flight_power_w": er["flying"] / tr["flying"] if tr["flying"] > 0 else None,
            "max_altitude_m": self.max_alt,
        }

    def judge(self, figures: dict[str, Any]) -> list[dict[str, Any]]:
        """Each criterion with the measured figure and pass/fail."""
        out = []
        for c in self.sc.criteria:
            x = figures.get(c.metric)
            out.append({"metric": c.metric, "label": c.label or c.metric, "op": c.op,
                        "value": c.value, "paper": c.paper, "measured": x,
                        "pass": c.holds(float(x) if isinstance(x, int | float) else None)})
        return out
