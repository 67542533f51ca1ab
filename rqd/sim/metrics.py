"""What a scenario run measures, from the daemon's state messages and the plant's ground
truth (:func:`rqd.sim.rig.truth_sample`), both sampled at the state rate. The same code serves
fast runs (truth read off the plant in-process) and real-time runs (truth over Zenoh).

Figures (keys of :meth:`Metrics.figures`): steps_completed_fraction, failsafes, transitions,
transition_overshoot_deg (largest angle past the target, any transition), touchdown_rate
(pivot rate just before reaching flat when lying down [rad/s]), pivot_violations (the pivot
lifted or slid during a transition), tip_overs, collisions, roll_rms_error_cm and
roll_max_error_cm (true position vs the rolling reference while tracking, after 2 s of
tracking), rolling_power_w (mean electrical power while rolling), rolling_j_per_m,
flight_power_w, max_altitude_m; per kilogram of vehicle: rolling_w_per_kg,
rolling_j_per_m_kg, flight_w_per_kg, flight_j_per_m_kg (horizontal distance flown), and the
paper's headline ratios as excess (range_ratio_excess = flying J/m over rolling J/m - 1,
time_ratio_excess = flying W over rolling W - 1); manual_flight_power_w (while the scripted
pilot flies). Circles (a rolling leg whose reference is a circle): circle_radial_rms_cm,
circle_radial_max_cm (distance from the fitted reference circle minus its radius, after 2 s
of tracking), circle_radius_m, circle_laps; rolling_yaw_jerk_rms (RMS third derivative of the
true heading while tracking [rad/s^3], the smoothness figure). Walls (a world with boxes):
min_wall_clearance_cm (plan-view gap between the upright footprint and the nearest box while
rolling), overflight_clearance_m (the flying vehicle's underside over a box's top, while
within R_w of it in plan view), corridor_passed (1 when the vehicle entered a roll's
corridor and left it at the far end). Scripted pilot (:mod:`rqd.sim.pilot`): pilot_roll_max_error_rad,
pilot_pitch_max_error_rad (and RMS), pilot_max_command_rad, pilot_seconds.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from rqd.config import Config
from rqd.sim.pilot import Pilot, tracking_errors
from rqd.sim.scenario import Scenario, ScriptRunner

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
        self._dist: dict[str, float] = {"rolling": 0.0, "flying": 0.0, "manual": 0.0}
        self._energy["manual"] = 0.0
        self._time["manual"] = 0.0
        self.pilot: Pilot | None = None
        """The scripted pilot, while and after it flies (set by the runner)."""
        self._segments: list[list[tuple[float, float, float, float, float, float]]] = []
        """Tracking legs after SETTLE: (t, x, y, ref_x, ref_y, true yaw) samples."""
        self._seg_open = False
        self._min_clear = math.inf
        self._corridors = [c for c in (_corridor_of(st.args) for st in sc.steps)
                           if c is not None]
        self._cor_state = [0] * len(self._corridors)  # 0 before, 1 inside, 2 passed
        g = cfg.vehicle.geometry
        self._rw, self._hw = g.wheel_radius, g.width_rolling / 2
        self._boxes = [_box_poly(b) for b in sc.world.boxes]
        self._tops = [b.center[2] + b.size[2] / 2 for b in sc.world.boxes]
        self._over = math.inf
        self.ready_at: float | None = None
        """When the links came up; failsafes before that are the start-up's, not the run's."""

    def on_sample(self, t: float, s: dict[str, Any], truth: dict[str, Any]) -> None:
        """One state message with the ground truth of the same moment."""
        p = truth["position"]
        x, y, z = float(p[0]), float(p[1]), float(p[2])
        mode, sub = str(s.get("mode")), str(s.get("substate"))
        ref = s.get("reference") or {}
        rp = ref.get("position") if ref.get("kind") == "path" else None
        self._trace(t, x, y, z, rp, s, truth)
        self.modes.append(f"{mode}/{sub}")
        self.max_alt = max(self.max_alt, z)
        if mode == "rolling" and sub == "tracking" and rp:
            self._tracking(t, x, y, rp, truth.get("yaw"), s.get("heading"))
        else:
            self._track_since = None
            self._seg_open = False
        if mode == "rolling":
            self._walls(x, y, truth.get("yaw", s.get("heading")))
        elif mode in ("taking_off", "flying", "landing") and self._boxes:
            self._overflight(x, y, z)
        self._transitions(mode, sub, truth)
        self._energy_step(t, x, y, mode, float(truth["power"]))

    def _trace(self, t: float, x: float, y: float, z: float, rp: Any, s: dict[str, Any],
               truth: dict[str, Any]) -> None:
        tr = self.trace
        tr["t"].append(t)
        tr["x"].append(x)
        tr["y"].append(y)
        tr["z"].append(z)
        tr["ref_x"].append(float(rp[0]) if rp else math.nan)
        tr["ref_y"].append(float(rp[1]) if rp else math.nan)
        tr["theta"].append(float(truth["theta"]))
        att = s.get("attitude") or [math.nan] * 3
        tr["roll"].append(att[0])
        tr["pitch"].append(att[1])
        tr["power"].append(float(truth["power"]))

    def _tracking(self, t: float, x: float, y: float, rp: Any, yaw: Any, heading: Any) -> None:
        """The rolling tracking error (true position vs the reference), after SETTLE s."""
        if self._track_since is None:
            self._track_since = t
        if t - self._track_since < SETTLE:
            return
        e = math.hypot(x - rp[0], y - rp[1])
        self._err2 += e * e
        self._errn += 1
        self._errmax = max(self._errmax, e)
        if not self._seg_open:
            self._segments.append([])
            self._seg_open = True
        if yaw is None:
            yaw = heading
        self._segments[-1].append((t, x, y, float(rp[0]), float(rp[1]),
                                   float(yaw) if yaw is not None else math.nan))

    def _transitions(self, mode: str, sub: str, truth: dict[str, Any]) -> None:
        """Transitions counted, their overshoot, and the plant's events during them."""
        th = float(truth["theta"])
        if mode == "transitioning":
            d = "up" if sub.startswith("to_roll") else "down"
            if self._dir != d:
                self._dir = d
                self.transitions += 1
            self._overshoot = max(self._overshoot, th - HALF_PI if d == "up" else -th)
        for ev in truth.get("events", ()):
            self._plant_event(ev["kind"])
        if mode != "transitioning":
            self._dir = None
        self._theta_rate = float(truth["theta_rate"])

    def _plant_event(self, k: str) -> None:
        if k in ("lift_off", "slide") and self._dir is not None:
            self.pivot_violations += 1
        elif k == "tip_over" and self._dir != "down":
            # leaving upright on purpose (lying down) is the plant's "back to the face"
            self.tip_overs += 1
        elif k == "collision":
            self.collisions += 1
        elif k == "touch_down" and self._dir == "down":
            self.touchdown_rates.append(abs(self._theta_rate))

    def _energy_step(self, t: float, x: float, y: float, mode: str, power: float) -> None:
        """Energy [J], time [s] and distance [m] per mode, and while the pilot flies."""
        dt = 0.0 if self._last_t is None else t - self._last_t
        self._last_t = t
        step = math.hypot(x - self._last_xy[0], y - self._last_xy[1]) \
            if self._last_xy is not None else 0.0
        self._last_xy = (x, y)
        if mode in self._energy:
            self._energy[mode] += power * dt
            self._time[mode] += dt
            self._dist[mode] += step
            if mode == "rolling":
                self._roll_d += step
        if self.pilot is not None and self.pilot.phase == "fly":
            self._energy["manual"] += power * dt
            self._time["manual"] += dt
            self._dist["manual"] += step

    def _overflight(self, x: float, y: float, z: float) -> None:
        """Height of the lying-flat wheel's underside over a box it is above (plan view)."""
        q = np.array([x, y])
        for b, top in zip(self._boxes, self._tops, strict=True):
            inside = _point_in(q, b)
            if inside or min(_seg_dist(q, b[i], b[(i + 1) % 4]) for i in range(4)) < self._rw:
                self._over = min(self._over, z - self._hw - top)

    def _walls(self, x: float, y: float, yaw: Any) -> None:
        """Wall clearance and corridor passage of the upright footprint at (x, y, yaw)."""
        if yaw is None or not math.isfinite(float(yaw)):
            return
        yaw = float(yaw)
        if self._boxes:
            fp = _rect(x, y, yaw, self._rw, self._hw)
            for b in self._boxes:
                self._min_clear = min(self._min_clear, _poly_distance(fp, b))
        for i, c in enumerate(self._corridors):
            (sx, sy), (ex, ey) = c["start"], c["end"]
            length = math.hypot(ex - sx, ey - sy)
            along = ((x - sx) * (ex - sx) + (y - sy) * (ey - sy)) / length
            if self._cor_state[i] == 0 and 0.0 <= along <= length:
                self._cor_state[i] = 1
            elif self._cor_state[i] == 1 and along > length + self._rw:
                self._cor_state[i] = 2

    def figures(self, runner: ScriptRunner, events: list[dict[str, Any]]) -> dict[str, Any]:
        """Every figure of the run (also completes :attr:`trace` with the pilot's samples)."""
        n = len(self.sc.steps)
        done = sum(1 for r in runner.records if r.reached_at is not None)
        t0 = self.ready_at if self.ready_at is not None else math.inf
        fs = [e for e in events if e.get("kind") == "failsafe" and e.get("level") != "info"
              and e.get("what") != "cleared" and float(e.get("t", 0.0)) >= t0]
        out: dict[str, Any] = {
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
            **self._energy_figures(),
        }
        out.update(self._per_kg(out))
        out.update(self._circles())
        out.update(self._world_figures())
        out.update(self._pilot_figures())
        return out

    def _energy_figures(self) -> dict[str, Any]:
        er, tr, dist = self._energy, self._time, self._dist

        def ratio(num: float, den: float, least: float = 0.0) -> float | None:
            return num / den if den > least else None
        return {
            "rolling_power_w": ratio(er["rolling"], tr["rolling"]),
            "rolling_j_per_m": ratio(er["rolling"], self._roll_d, 0.05),
            "flight_power_w": ratio(er["flying"], tr["flying"]),
            "flight_j_per_m": ratio(er["flying"], dist["flying"], 1.0),
            "manual_flight_power_w": ratio(er["manual"], tr["manual"]),
            "max_altitude_m": self.max_alt,
            "rolling_seconds": tr["rolling"],
            "rolling_distance_m": self._roll_d,
            "flight_seconds": tr["flying"],
            "flight_distance_m": dist["flying"],
        }

    def _world_figures(self) -> dict[str, Any]:
        return {
            "min_wall_clearance_cm": (100 * self._min_clear if math.isfinite(self._min_clear)
                                      else None),
            "overflight_clearance_m": self._over if math.isfinite(self._over) else None,
            "corridor_passed": (float(all(st == 2 for st in self._cor_state))
                                if self._corridors else None),
        }

    def _pilot_figures(self) -> dict[str, Any]:
        """The scripted pilot's tracking errors (and its samples into :attr:`trace`)."""
        if self.pilot is None:
            return {}
        out = {**tracking_errors(self.pilot.samples), "pilot_phase": self.pilot.phase}
        sm = self.pilot.samples
        self.trace["pilot_t"] = [x.t for x in sm]
        self.trace["roll_cmd"] = [x.roll_cmd for x in sm]
        self.trace["pitch_cmd"] = [x.pitch_cmd for x in sm]
        self.trace["roll_fc"] = [x.roll for x in sm]
        self.trace["pitch_fc"] = [x.pitch for x in sm]
        return out

    def _per_kg(self, f: dict[str, Any]) -> dict[str, Any]:
        m = self.cfg.vehicle.mass

        def kg(x: Any) -> float | None:
            return float(x) / m if isinstance(x, int | float) else None
        rw, rj = f["rolling_power_w"], f["rolling_j_per_m"]
        fw, fj = f["flight_power_w"], f["flight_j_per_m"]
        return {"rolling_w_per_kg": kg(rw), "rolling_j_per_m_kg": kg(rj),
                "flight_w_per_kg": kg(fw), "flight_j_per_m_kg": kg(fj),
                "manual_flight_w_per_kg": kg(f["manual_flight_power_w"]),
                "time_ratio_excess": fw / rw - 1 if fw and rw else None,
                "range_ratio_excess": fj / rj - 1 if fj and rj else None}

    def _circles(self) -> dict[str, Any]:
        """Radial error on circular legs, and the heading's jerk on every tracked leg."""
        rad: list[float] = []
        radius = laps = None
        jerks: list[float] = []
        for seg in self._segments:
            a = np.asarray(seg, dtype=float)
            if len(a) < 10:
                continue
            yaw = np.unwrap(a[:, 5])
            if np.all(np.isfinite(yaw)) and len(a) > 8:
                dt = np.gradient(a[:, 0])
                j = np.gradient(np.gradient(np.gradient(yaw) / dt) / dt) / dt
                jerks += [float(x) for x in j[3:-3]]
            fit = _fit_circle(a[:, 3], a[:, 4])
            if fit is None:
                continue
            cx, cy, r = fit
            res = np.hypot(a[:, 3] - cx, a[:, 4] - cy) - r
            if r > 50 or float(np.max(np.abs(res))) > 1e-3:
                continue  # not a circle
            rad += [float(e) for e in np.hypot(a[:, 1] - cx, a[:, 2] - cy) - r]
            ang = np.unwrap(np.arctan2(a[:, 4] - cy, a[:, 3] - cx))
            radius = r
            laps = (laps or 0.0) + abs(float(ang[-1] - ang[0])) / (2 * math.pi)
        e = np.abs(np.asarray(rad))
        return {
            "circle_radial_rms_cm": 100 * float(np.sqrt(np.mean(e * e))) if len(e) else None,
            "circle_radial_max_cm": 100 * float(np.max(e)) if len(e) else None,
            "circle_radius_m": radius,
            "circle_laps": laps,
            "rolling_yaw_jerk_rms": (float(np.sqrt(np.mean(np.square(jerks)))) if jerks
                                     else None),
        }

    def judge(self, figures: dict[str, Any]) -> list[dict[str, Any]]:
        """Each criterion with the measured figure, pass/fail and (with an aim) aim met; a
        criterion with ``gate = false`` is reported but always counts as passed."""
        out = []
        for c in self.sc.criteria:
            x = figures.get(c.metric)
            xv = float(x) if isinstance(x, int | float) else None
            ok = c.holds(xv)
            out.append({"metric": c.metric, "label": c.label or c.metric, "op": c.op,
                        "value": c.value, "paper": c.paper, "measured": x,
                        "pass": ok or not c.gate, "met": ok, "gate": c.gate,
                        "aim": c.aim, "aim_met": c.aim_met(xv), "note": c.note})
        return out


def _corridor_of(args: dict[str, Any]) -> dict[str, Any] | None:
    path = args.get("path")
    if isinstance(path, dict) and isinstance(path.get("corridor"), dict):
        c = path["corridor"]
        if {"start", "end", "width"} <= set(c):
            return {"start": tuple(map(float, c["start"])), "end": tuple(map(float, c["end"])),
                    "width": float(c["width"])}
    return None


def _rect(x: float, y: float, yaw: float, half_len: float, half_wid: float) -> np.ndarray:
    """Corners (4, 2) of a plan-view rectangle centred at (x, y) along ``yaw`` [m]."""
    c, s = math.cos(yaw), math.sin(yaw)
    u = np.array([c, s]) * half_len
    v = np.array([-s, c]) * half_wid
    p = np.array([x, y])
    return np.array([p + u + v, p - u + v, p - u - v, p + u - v])


def _box_poly(b: Any) -> np.ndarray:
    return _rect(b.center[0], b.center[1], b.yaw, b.size[0] / 2, b.size[1] / 2)


def _seg_dist(p: np.ndarray, a: np.ndarray, b: np.ndarray) -> float:
    ab = b - a
    t = float(np.clip(np.dot(p - a, ab) / max(float(np.dot(ab, ab)), 1e-18), 0.0, 1.0))
    return float(np.hypot(*(p - (a + t * ab))))


def _point_in(q: np.ndarray, poly: np.ndarray) -> bool:
    """Whether point q lies inside the convex quadrilateral (either winding)."""
    signs = []
    for i in range(4):
        e, d = poly[(i + 1) % 4] - poly[i], q - poly[i]
        signs.append(float(e[0] * d[1] - e[1] * d[0]))
    return all(v >= 0 for v in signs) or all(v <= 0 for v in signs)


def _overlap(a: np.ndarray, b: np.ndarray) -> bool:
    """Separating axis test for two convex quadrilaterals."""
    for poly in (a, b):
        for i in range(4):
            e = poly[(i + 1) % 4] - poly[i]
            n = np.array([-e[1], e[0]])
            pa, pb = a @ n, b @ n
            if pa.max() < pb.min() or pb.max() < pa.min():
                return False
    return True


def _poly_distance(a: np.ndarray, b: np.ndarray) -> float:
    """Plan-view gap between two rectangles [m] (negative: they overlap, -penetration bound)."""
    if _overlap(a, b):
        return -min(_seg_dist(p, b[i], b[(i + 1) % 4]) for p in a for i in range(4))
    return min(min(_seg_dist(p, q[i], q[(i + 1) % 4]) for p in r for i in range(4))
               for r, q in ((a, b), (b, a)))


def _fit_circle(x: np.ndarray, y: np.ndarray) -> tuple[float, float, float] | None:
    """Least-squares (Kasa) circle through points: centre and radius [m], None if degenerate."""
    if len(x) < 3 or float(np.ptp(x)) + float(np.ptp(y)) < 1e-3:
        return None
    a = np.column_stack([x, y, np.ones_like(x)])
    rhs = x * x + y * y
    try:
        sol, *_ = np.linalg.lstsq(a, rhs, rcond=None)
    except np.linalg.LinAlgError:
        return None
    cx, cy = sol[0] / 2, sol[1] / 2
    r2 = sol[2] + cx * cx + cy * cy
    if not math.isfinite(r2) or r2 <= 0:
        return None
    return float(cx), float(cy), math.sqrt(r2)
