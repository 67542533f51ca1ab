"""Plant benchmark: how many times faster than real time the plant runs, and its power figures.

``python -m rqd.bench.plant`` prints the figures; :func:`run` returns them. Scenarios:
rolling the 0.25 m circle at w_w = 1 rad/s (experiment 6, rotors making the yaw couple),
flying (hover with an aggressive thrust modulation), and the electrical power of rolling,
hover and aggressive flight. Wall-clock figures are printed, never asserted.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import dataclass

import numpy as np

from rqd.bench.stats import summarize, table
from rqd.config import Config, load_config
from rqd.config.vehicle import Vehicle
from rqd.controllers import rotor
from rqd.controllers.mixer import rotor_positions
from rqd.controllers.wheel import servo_torque, torque_for_force
from rqd.drivers.fake.battery import PowerModel
from rqd.drivers.fake.plant import Plant


@dataclass
class CircleDriver:
    """A small rolling controller for tests and benchmarks (not the MPC).

    Holds the wheel speed ``wheel_rate`` [rad/s] with a feed-forward + P servo torque and
    the yaw rate that makes a circle of ``radius`` [m] (``clockwise`` per experiment 6) with
    a feed-forward + P yaw couple from a pure rotor couple F1 = F2 = -F3 = -F4 (no lateral
    force, no tipping moment). ``radius = inf`` rolls straight.
    """

    vehicle: Vehicle
    wheel_rate: float = 1.0
    radius: float = 0.25
    clockwise: bool = True
    k_wheel: float = 0.5
    k_yaw: float = 0.2

    def yaw_rate_demand(self) -> float:
        """Yaw rate the circle needs [rad/s]."""
        if not math.isfinite(self.radius):
            return 0.0
        v = self.wheel_rate * self.vehicle.geometry.wheel_radius
        r = v / self.radius
        return -r if self.clockwise else r

    def apply(self, plant: Plant) -> None:
        """Set servo torque and rotor commands from the plant's wheel and yaw rates."""
        veh = self.vehicle
        w = veh.wheel
        r_w = veh.geometry.wheel_radius
        normal = veh.weight
        # wheel: overcome rolling resistance and gimbal drag, plus P on the speed error
        v = self.wheel_rate * r_w
        force = w.rolling_resistance * normal + (w.gimbal_drag + veh.rotor.drag_coefficient) * v
        tau_s = servo_torque(w, torque_for_force(veh, force))
        tau_s += self.k_wheel * (self.wheel_rate - plant.wheel_rate())
        plant.set_servo_torque(tau_s)
        # yaw: overcome the turning resistance, plus P on the rate error
        r_d = self.yaw_rate_demand()
        tau = math.copysign(w.turning_resistance, r_d) if r_d != 0.0 else 0.0
        tau += w.turning_damping * r_d + self.k_yaw * (r_d - plant.yaw_rate())
        plant.set_rotor_commands(couple_speeds(veh, tau))


def couple_speeds(vehicle: Vehicle, yaw_torque: float) -> np.ndarray:
    """Rotor speeds [rad/s] for a pure upright yaw couple ``yaw_torque`` [N m] (ccw > 0).

    With the mixer's layout the couple is -sum x_i F_i, so F1 = F2 = -F3 = -F4 = f with
    f = -yaw_torque / (4 a).
    """
    a = float(rotor_positions(vehicle)[0, 0])
    f = -yaw_torque / (4.0 * a)
    return rotor.speed_for_thrust(vehicle.rotor, [f, f, -f, -f]).omega


def _timed_step(plant: Plant, dt: float, wall: list[float], cpu: list[float]) -> None:
    t0, c0 = time.perf_counter(), time.thread_time()
    plant.step(dt)
    wall.append(time.perf_counter() - t0)
    cpu.append(time.thread_time() - c0)


def _rtf(chunk: float, wall: list[float], cpu: list[float]) -> dict[str, float]:
    """Real-time factors: per-chunk median (robust to host stalls), overall, CPU-time based."""
    s = summarize(wall, stall=10 * sorted(wall)[len(wall) // 2])
    return {"median": chunk / s.median, "overall": chunk * len(wall) / sum(wall),
            "cpu": chunk * len(cpu) / max(sum(cpu), 1e-9), "stalls": float(s.stalls)}


def _roll(vehicle: Vehicle, seconds: float, rate: float
          ) -> tuple[dict[str, float], float, Plant]:
    """Experiment 6 for ``seconds``: real-time factors, mean power of the second half [W]."""
    plant = Plant(vehicle, rate=rate)
    drv = CircleDriver(vehicle)
    plant.place_upright(wheel_rate=1.0, yaw_rate=drv.yaw_rate_demand())
    ctl_dt = 0.02
    n = round(seconds / ctl_dt)
    wall: list[float] = []
    cpu: list[float] = []
    e0 = 0.0
    t_meas = 0.0
    for k in range(n):
        drv.apply(plant)
        _timed_step(plant, ctl_dt, wall, cpu)
        if k == n // 2:
            e0, t_meas = plant.battery.energy_j, plant.t
    power = (plant.battery.energy_j - e0) / (plant.t - t_meas)
    return _rtf(ctl_dt, wall, cpu), power, plant


def _fly(vehicle: Vehicle, seconds: float, rate: float,
         mean: float = 1.0, swing: float = 0.0) -> tuple[dict[str, float], float]:
    """Fly far above the floor with thrust per rotor W/4 (mean + swing sin(2 pi t + phase_i));
    real-time factors and mean power [W]."""
    plant = Plant(vehicle, rate=rate)
    plant.place_airborne((0.0, 0.0, 1000.0))
    hover_f = vehicle.weight / 4.0
    ctl_dt = 0.01
    n = round(seconds / ctl_dt)
    wall: list[float] = []
    cpu: list[float] = []
    phases = (0.0, math.pi / 2, math.pi, 3 * math.pi / 2)
    plant.set_rotor_speeds(rotor.speed_for_thrust(vehicle.rotor, [hover_f * mean] * 4).omega)
    for k in range(n):
        t = k * ctl_dt
        f = [hover_f * (mean + swing * math.sin(2 * math.pi * t + ph)) for ph in phases]
        plant.set_rotor_commands(rotor.speed_for_thrust(vehicle.rotor, f).omega)
        _timed_step(plant, ctl_dt, wall, cpu)
    return _rtf(ctl_dt, wall, cpu), plant.battery.energy_j / plant.t


def hover_power(vehicle: Vehicle, thrust_to_weight: float = 1.0) -> float:
    """Electrical power [W] with four rotors sharing ``thrust_to_weight`` m g evenly."""
    pm = PowerModel.from_vehicle(vehicle)
    f = vehicle.weight * thrust_to_weight / 4.0
    w = float(rotor.speed_for_thrust(vehicle.rotor, [f]).omega[0])
    return pm.total((f,) * 4, (w,) * 4, 0.0, 0.0)


def run(quick: bool = False, config: Config | None = None) -> dict[str, float]:
    """Measure and return the figures: real-time factors of the plant alone (per-chunk
    median of wall time, overall wall, and thread CPU time, which a machine shared with other
    jobs leaves less noisy) while rolling and while flying, and powers [W]."""
    cfg = config if config is not None else load_config(_sim_toml())
    v = cfg.vehicle
    rate = cfg.fakes.plant_rate
    secs = 2.0 if quick else 10.0
    roll, p_roll, plant = _roll(v, secs, rate)
    fly, _ = _fly(v, secs, rate, 1.0, 0.3)
    _, p_aggr = _fly(v, 2.0 if quick else 10.0, rate, 1.6, 0.6)
    p_hover = hover_power(v)
    lo, hi = 1.0, 3.5
    for _ in range(40):  # thrust-to-weight whose even-split power is the paper's 987 W
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if hover_power(v, mid) < 987.0 else (lo, mid)
    out: dict[str, float] = {"plant_rate_hz": rate}
    for name, r in (("rolling", roll), ("flying", fly)):
        for k, x in r.items():
            out[f"rtf_{name}_{k}"] = x
    out.update({
        "power_rolling_w": p_roll,
        "power_rolling_w_per_kg": p_roll / v.mass,
        "power_hover_w": p_hover,
        "power_aggressive_w": p_aggr,
        "thrust_to_weight_for_987w": 0.5 * (lo + hi),
        "rolling_radius_m": _radius(plant),
    })
    return out


def render(res: dict[str, float]) -> str:
    """The figures as a table."""
    rows = [["plant", "median x RT", "overall x RT", "cpu x RT", "stalls"]]
    for name in ("rolling", "flying"):
        rows.append([name] + [f"{res[f'rtf_{name}_{k}']:.0f}"
                              for k in ("median", "overall", "cpu", "stalls")])
    powers = [["power (exp. 6 circle / hover / aggressive)", "W"],
              ["rolling, w_w = 1 rad/s, r = 0.25 m", f"{res['power_rolling_w']:.1f}"],
              ["  per kg (paper 15.7)", f"{res['power_rolling_w_per_kg']:.1f}"],
              ["hover", f"{res['power_hover_w']:.0f}"],
              ["aggressive (1.6 +- 0.6 m g per rotor)", f"{res['power_aggressive_w']:.0f}"],
              ["thrust/weight for the paper's 987 W", f"{res['thrust_to_weight_for_987w']:.2f}"]]
    return table(rows) + "\n\n" + table(powers)


def _radius(plant: Plant) -> float:
    """The circle's radius from the plant's speed and yaw rate [m]."""
    r = plant.yaw_rate()
    return abs(plant.ground_speed() / r) if r != 0.0 else math.inf


def _sim_toml() -> str:
    from rqd.config import bundled_config_dir

    return str(bundled_config_dir() / "sim.toml")


def main() -> None:
    """Print the figures."""
    figs = run()
    print(render(figs))
    print(json.dumps({k: round(x, 3) for k, x in figs.items()}, indent=2))


if __name__ == "__main__":
    main()
