"""Cost of the rolling EKF (:mod:`rqd.controllers.estimator`): a prediction, an odometry and a
gyro update, a mocap update with buffer-and-replay delay compensation (and how many events it
replayed), and a theta-filter update, on a 0.25 m circle at 0.18 m/s with the fake plant's
sensor rates (mocap 100 Hz, wheel and gyro 200 Hz) and mocap latencies of 20 and 50 ms.

``python -m rqd.bench.estimator [--quick]`` prints the table; :func:`run` returns the figures
(microseconds).
"""

from __future__ import annotations

import argparse
import math
import time
from typing import Any

import numpy as np

from rqd.bench.stats import summarize, table
from rqd.config import bundled_config_dir, load_config
from rqd.config.estimator import Estimator as EstimatorConfig
from rqd.controllers.estimator import MocapSample, RollingEstimator, ThetaEstimator

STALL = 0.005
"""A call over 5 ms is a host stall, counted apart [s]."""
RADIUS, SPEED = 0.25, 0.18


def _pose(t: float) -> tuple[float, float, float]:
    r = SPEED / RADIUS
    a = r * t
    return RADIUS * math.sin(a), RADIUS * (1 - math.cos(a)), a


def _quat(yaw: float) -> tuple[float, float, float, float]:
    """Upright (rolled pi/2 about body x), heading yaw."""
    cz, sz = math.cos(yaw / 2), math.sin(yaw / 2)
    c = math.sqrt(0.5)
    return (cz * c, cz * c, sz * c, sz * c)


def _stream(seconds: float, latency: float) -> dict[str, Any]:
    cfg = load_config(bundled_config_dir() / "sim.toml")
    est = RollingEstimator(EstimatorConfig(), cfg.vehicle)
    rng = np.random.default_rng(0)
    rw = cfg.vehicle.geometry.wheel_radius
    yaw_rate = SPEED / RADIUS
    events: list[tuple[float, int, float]] = []  # (arrival, kind, capture time)
    for k in range(int(seconds * 100)):
        events.append((k * 0.01 + latency, 0, k * 0.01))
    for k in range(int(seconds * 200)):
        events.append((k * 0.005 + 0.002, 1, k * 0.005))
        events.append((k * 0.005 + 0.002, 2, k * 0.005))
    events.sort()
    times: dict[str, list[float]] = {"odometry": [], "gyro": [], "mocap": [], "predict": [],
                                     "state": []}
    replayed: list[int] = []
    warm = 1.0
    for ta, kind, tc in events:
        if kind == 0:
            x, y, a = _pose(tc)
            s = MocapSample(tc, (x + rng.normal(0, 1e-3), y + rng.normal(0, 1e-3), 0.18),
                            _quat(a + rng.normal(0, 0.0087)))
            t0 = time.perf_counter()
            u = est.mocap(ta, s)
            dt = time.perf_counter() - t0
            if ta > warm:
                times["mocap"].append(dt)
                replayed.append(u.replayed)
        elif kind == 1:
            w = SPEED / rw + rng.normal(0, 0.005)
            t0 = time.perf_counter()
            est.odometry(tc, w)
            dt = time.perf_counter() - t0
            if ta > warm:
                times["odometry"].append(dt)
        else:
            g = yaw_rate + 0.02 + rng.normal(0, 0.005)
            t0 = time.perf_counter()
            est.gyro(tc, g)
            dt = time.perf_counter() - t0
            if ta > warm:
                times["gyro"].append(dt)
            t0 = time.perf_counter()
            est.state(ta + 0.003)
            dt = time.perf_counter() - t0
            if ta > warm:
                times["state"].append(dt)
    # a committed one-step prediction, on the same filter
    last = est.state()
    assert last is not None
    t = last.t
    for _ in range(len(times["odometry"])):
        t += 0.005
        t0 = time.perf_counter()
        est.predict(t)
        times["predict"].append(time.perf_counter() - t0)
    out: dict[str, Any] = {k: summarize(v, STALL).as_dict(1e6) for k, v in times.items()}
    out["replayed_median"] = float(np.median(replayed)) if replayed else 0.0
    out["replayed_max"] = int(max(replayed, default=0))
    return out


def _theta(n: int) -> dict[str, Any]:
    f = ThetaEstimator(EstimatorConfig().theta)
    xs: list[float] = []
    for k in range(n):
        t = k * 0.005
        q = _quat(0.1)
        t0 = time.perf_counter()
        f.update(t, q, (0.01 * math.sin(t), 0.0, 0.0))
        xs.append(time.perf_counter() - t0)
    return summarize(xs[10:], STALL).as_dict(1e6)


def run(quick: bool = False) -> dict[str, Any]:
    """Per-call costs [us] at 20 ms and 50 ms mocap latency, and the theta filter's."""
    secs = 3.0 if quick else 20.0
    return {"latency_20ms": _stream(secs, 0.02), "latency_50ms": _stream(secs, 0.05),
            "theta_update": _theta(int(secs * 200))}


def render(res: dict[str, Any]) -> str:
    """The figures as a table."""
    rows = [["call", "n", "median us", "p99 us", "stalls"]]
    names = [("predict", "predict (one 5 ms step, committed)"),
             ("state", "state(t) read at the tick (predict, not committed)"),
             ("odometry", "odometry update (in order)"),
             ("gyro", "gyro update (in order)"),
             ("mocap", "mocap update with replay")]
    for lat in ("latency_20ms", "latency_50ms"):
        r = res[lat]
        for k, label in names:
            s = r[k]
            if k == "mocap":
                label = (f"{label} (replays {r['replayed_median']:.0f} events median, "
                         f"{r['replayed_max']} max)")
            rows.append([f"{lat[8:]}: {label}", str(s["n"]), f"{s['median']:.1f}",
                         f"{s['p99']:.1f}", str(s["stalls"])])
    s = res["theta_update"]
    rows.append(["theta filter update", str(s["n"]), f"{s['median']:.1f}", f"{s['p99']:.1f}",
                 str(s["stalls"])])
    return ("Estimator (rolling EKF: mocap 100 Hz delayed, wheel + gyro 200 Hz)\n"
            + table(rows))


def main(argv: list[str] | None = None) -> None:
    """``python -m rqd.bench.estimator [--quick]``."""
    ap = argparse.ArgumentParser(prog="python -m rqd.bench.estimator")
    ap.add_argument("--quick", action="store_true", help="3 s of data instead of 20 s")
    print(render(run(quick=ap.parse_args(argv).quick)))


if __name__ == "__main__":
    main()
