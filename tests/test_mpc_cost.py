"""The paper's MPC cost (Eq. 16 as printed) beside ours: the same circle, both forms."""

from __future__ import annotations

import math

import numpy as np

from rqd.config import Config
from rqd.controllers.mpc import RollingMpc
from rqd.controllers.paths import build_path, parse_path

DT = 0.02


def _circle_rms(cfg: Config, cost: str) -> tuple[float, float, list[str]]:
    """(radial RMS [m] after 3 s, mean signed radial error [m], failures) of a perfect
    unicycle on the 0.25 m circle at 0.18 m/s under the MPC with ``cost``."""
    mc = cfg.controllers.mpc.model_copy(update={"cost": cost, "time_limit": 1.0})
    mpc = RollingMpc(mc, cfg.vehicle)
    spec = parse_path({"kind": "circle", "radius": 0.25, "clockwise": True, "speed": 0.18})
    path = build_path(spec, cfg.controllers, (0.0, 0.0, 0.0), 0.0)
    x = np.zeros(4)
    centre = None
    radial, bad = [], []
    for i in range(round(15.0 / DT)):
        t = i * DT
        cmd, st = mpc.compute(x, path.horizon(t, mc.horizon, mc.dt), t)
        if not st.ok:
            bad.append(st.reason)
        for _ in range(10):
            h = DT / 10
            x = x + h * np.array([x[2] * math.cos(x[3]), x[2] * math.sin(x[3]), cmd.accel,
                                  cmd.yaw_rate])
        if centre is None:
            lap = 2 * math.pi * 0.25 / 0.18
            ref, _, _ = path.sample(np.linspace(3.0, 3.0 + lap, 400))
            centre = ref[:, :2].mean(axis=0)
        if t > 3.0:
            radial.append(math.dist(x[:2], centre) - 0.25)
    r = np.array(radial)
    return float(np.sqrt(np.mean(r * r))), float(r.mean()), bad


def test_paper_cost_leaves_a_steady_offset(sim_config: Config) -> None:
    """||u||_R charges the yaw rate a circle needs, so the paper's form cuts inside the
    circle by a steady offset; ours (R on the deviation from the feed-forward) does not."""
    ours, _, bad0 = _circle_rms(sim_config, "ours")
    paper, paper_mean, bad1 = _circle_rms(sim_config, "paper")
    assert not bad0 and not bad1
    assert ours < 0.002
    assert paper > 3 * ours and abs(paper_mean) > 0.5 * paper
