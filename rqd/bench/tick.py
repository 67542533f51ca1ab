"""The control tick: snapshot -> core.step -> controllers -> allocation -> the encoded CAN
frame and MAVLink message, timed per tick while rolling a circle and during a stand-up.

``python -m rqd.bench.tick`` prints the table; :func:`run` returns the figures (microseconds).
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np
from pymavlink.dialects.v20 import ardupilotmega as mav

from rqd.bench.stats import summarize, table
from rqd.config import Config, bundled_config_dir, load_config
from rqd.controllers import wheel as gear
from rqd.core.requests import parse_request
from rqd.drivers.fake.fc import FakeFC
from rqd.drivers.fake.servo import FakeRmdx
from rqd.drivers.rotors import rotor_command
from rqd.drivers.servo import make_backend
from rqd.pipeline.tick import Tick
from rqd.sim.fast import build_plant
from rqd.sim.inproc import InProcessFc, InProcessServo, snapshot
from rqd.sim.scenario import Start

STALL = 0.005


def _encode(cfg: Config, backend: Any, mavlink: Any, act: Any) -> None:
    """What the drivers would put on the wire for this actuation."""
    if act.wheel == "torque":
        lim = gear.servo_torque_limit(cfg.vehicle.wheel)
        tau = max(-lim, min(lim, gear.servo_torque(cfg.vehicle.wheel, act.wheel_torque)))
        backend.torque(tau)
    if act.rotors is not None:
        rc = rotor_command(cfg.vehicle, np.asarray(act.rotors))
        a = [float(x) for x in rc.actuator]
        mavlink.command_long_encode(1, 1, mav.MAV_CMD_DO_SET_ACTUATOR, 0, *a, 0.0, 0.0,
                                    0.0).pack(mavlink)


def _phase(cfg: Config, script: list[tuple[str, dict[str, Any], float]], seconds: float
           ) -> tuple[list[float], list[float]]:
    """Run the stack in virtual time and time only the tick + encoding of each control step:
    (wall times, CPU times of this thread) [s]. The CPU time leaves out what the host spent
    on other processes (on a loaded machine the wall median is theirs as much as ours)."""
    from rqd.sim.scenario import load_scenario

    sc = load_scenario("smoke").model_copy(update={"start": Start(posture="flat")})
    plant = build_plant(cfg, sc)
    fake_fc = FakeFC(cfg, plant, now=0.0)
    fc = InProcessFc(cfg, fake_fc)
    servo = InProcessServo(cfg, FakeRmdx(cfg.links.servo.motor_id, cfg.vehicle.wheel, plant))
    tick = Tick(cfg)
    backend = make_backend(cfg.links.servo, cfg.vehicle.wheel)
    mavlink = mav.MAVLink(None, srcSystem=cfg.links.fc.system_id, srcComponent=191)
    h = 1.0 / cfg.fakes.plant_rate
    t, nxt, n = 0.0, 0.0, 0
    times: list[float] = []
    cpu: list[float] = []
    sent = 0
    t_measure = None
    while t < seconds + 8.0:
        if t + 1e-9 >= nxt:
            fc.heartbeat(t)
            snap = snapshot(t, fc, servo)
            envs = []
            if sent < len(script) and t >= sum(s[2] for s in script[:sent]) + 0.5:
                v, a, _ = script[sent]
                envs.append(tick.envelope(parse_request(v, a)))
                sent += 1
                if sent == len(script):
                    t_measure = t
            c0 = time.thread_time()
            t0 = time.perf_counter()
            res = tick.step(t, snap, envs)
            _encode(cfg, backend, mavlink, res.actuation)
            dt = time.perf_counter() - t0
            dc = time.thread_time() - c0
            if t_measure is not None and t > t_measure + 0.2:
                times.append(dt)
                cpu.append(dc)
            from rqd.sim.inproc import apply
            apply(res.actuation, res.estimate.heading if res.estimate else 0.0, t, fc, servo)
            nxt += tick.period()
            if t_measure is not None and t > t_measure + seconds:
                break
        fc.on_tick(fake_fc.tick(t), t)
        servo.tick(t)
        plant.step(h)
        n += 1
        t = n * h
    return times, cpu


def run(quick: bool = False) -> dict[str, Any]:
    """Tick figures in microseconds for rolling (MPC) and standing up (computed torque)."""
    cfg = load_config(bundled_config_dir() / "sim.toml")
    secs = 4.0 if quick else 15.0
    circle = {"path": {"kind": "circle", "radius": 0.25, "clockwise": False, "speed": 0.18}}
    Script = list[tuple[str, dict[str, Any], float]]
    rolling: Script = [("arm", {}, 1.0), ("transition", {"to": "rolling"}, 4.0),
                       ("roll", circle, 0.0)]
    standing: Script = [("arm", {}, 1.0), ("transition", {"to": "rolling"}, 0.0)]
    out: dict[str, Any] = {"target_median_us": 300.0}
    for name, script, s in (("rolling", rolling, secs), ("transition", standing, 1.6)):
        wall, cpu = _phase(cfg, script, s)
        out[name] = summarize(wall, STALL).as_dict(1e6)
        out[name]["cpu_median"] = summarize(cpu).median * 1e6
    return out


def render(res: dict[str, Any]) -> str:
    """The figures as a table."""
    rows = [["tick (core+controllers+allocation+encode)", "n", "median us", "p99 us", "stalls",
             "cpu median us"]]
    for k in ("rolling", "transition"):
        s = res[k]
        rows.append([k, str(s["n"]), f"{s['median']:.0f}", f"{s['p99']:.0f}", str(s["stalls"]),
                     f"{s['cpu_median']:.0f}"])
    return f"Control tick (target median <= {res['target_median_us']:.0f} us)\n" + table(rows)


if __name__ == "__main__":
    print(render(run(quick=True)))
