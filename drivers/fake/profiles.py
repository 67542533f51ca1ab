"""Uncertainty profiles: named sampling distributions over :class:`rqd.config.truth.Truth`.

A profile maps fields of the truth to a :class:`Range`, each with the reason for its width.
``sample(name, seed)`` draws one truth; the same (profile, seed) always gives the same truth
(numpy's PCG64 seeded with the seed and the profile's name). Fields a profile leaves out stay
nominal. Per-rotor fields draw one error common to the four rotors (the estimate's) plus each
rotor's own spread; vector fields (CG offset, IMU biases) draw each component independently.

- ``none``: the nominal vehicle (the plant is the controllers' model).
- ``default``: what a careful build of this vehicle would have: the estimates of
  ``configs/roller-quadrotor.toml`` checked once on the bench, no more. At least as wide as
  the perturbation issue 19 measured the stack against (mass +-8 %, inertias +-20 %, k_f
  +-10 %, k_m and k_f,rev +-15 %, motor time constant +-50 %, resistances +-50 %, servo torque
  constant +-10 %, pivot-to-CG +-5 %, a 0.3 N floor disturbance).
- ``harsh``: a rushed build on a worse floor: about twice ``default``.
"""

from __future__ import annotations

import zlib
from dataclasses import dataclass
from typing import Any

import numpy as np

from rqd.config import Config
from rqd.config.truth import Truth


@dataclass(frozen=True)
class Range:
    """A field's distribution: uniform on [lo, hi] (for a bool field: True with probability
    ``hi``); per-rotor fields add each rotor's own uniform [-spread, spread]."""

    lo: float
    hi: float
    reason: str
    spread: float = 0.0

    def __post_init__(self) -> None:
        if not self.lo <= self.hi:
            raise ValueError(f"range [{self.lo}, {self.hi}]: lo must not exceed hi")
        if self.spread < 0:
            raise ValueError(f"spread must be >= 0 (got {self.spread})")


def _default() -> dict[str, Range]:
    return {
        "mass_rel": Range(-0.08, 0.08, "battery packs of one type differ by 10-20 g, cables, "
                                       "screws and the foam guard by as much again; weighed "
                                       "once, the config keeps the paper's 1.5 kg"),
        "cg_across_axis": Range(-0.009, 0.009, "the battery strap places the 190 g pack "
                                               "within about 1 cm: H_g within +-5 %"),
        "cg_along_axis": Range(-0.005, 0.005, "the stack (Jetson above, battery below the "
                                              "frame) balanced by eye"),
        "ixx_rel": Range(-0.2, 0.2, "inertias are a rim model's estimate, not a swing test"),
        "iyy_rel": Range(-0.2, 0.2, "as ixx"),
        "izz_rel": Range(-0.2, 0.2, "as ixx"),
        "yaw_rolling_rel": Range(-0.2, 0.2, "as ixx"),
        "wheel_spin_rel": Range(-0.2, 0.2, "the rim's mass and spokes estimated, not weighed"),
        "k_f_rel": Range(-0.1, 0.1, "k_f is the spec's hover estimate; props of one batch "
                                    "differ by a few %", spread=0.03),
        "k_m_rel": Range(-0.15, 0.15, "k_m / k_f = 0.015 m is a typical 5-inch figure",
                         spread=0.05),
        "k_f_rev_rel": Range(-0.15, 0.15, "reversed thrust of a pitched prop is rarely "
                                          "measured (0.6 k_f assumed)", spread=0.05),
        "time_constant_rel": Range(-0.5, 0.5, "the 30 ms motor lag is a guess; it depends on "
                                              "the ESC's settings and the prop", spread=0.1),
        "esc_reversal_delay": Range(0.0, 0.03, "a 3D ESC brakes to a stop and restarts the "
                                               "motor the other way: tens of ms"),
        "esc_dead_band": Range(0.0, 150.0, "below its startup speed an ESC does not spin "
                                           "the motor (DShot 48 is about 110 rad/s)"),
        "torque_constant_rel": Range(-0.1, 0.1, "the servo's k_t from its datasheet, "
                                                "+-10 % between units and with temperature"),
        "servo_friction": Range(0.0, 0.02, "bevel gears and the servo's seals (not in the "
                                           "nominal model at all)"),
        "rolling_resistance_rel": Range(-0.5, 0.5, "C_rr of rubber on foam is an estimate; "
                                                   "floors differ"),
        "gimbal_drag_rel": Range(-0.5, 0.5, "horn-gimbal drag is an estimate"),
        "turning_resistance_rel": Range(-0.5, 0.5, "the contact patch's scrub is an estimate"),
        "turning_damping_rel": Range(-0.5, 0.5, "as turning resistance"),
        "support_stiffness_rel": Range(-0.3, 0.3, "the horn gimbals' flex is an estimate"),
        "support_damping_rel": Range(-0.3, 0.3, "as support stiffness"),
        "friction_rel": Range(-0.15, 0.15, "rubber on foam, dust, wear"),
        "wheel_slip": Range(0.0, 0.02, "a soft rim on foam rolls a little short"),
        "floor_compliance": Range(1.0, 1.0, "the paper's foam floor gives under the rim"),
        "floor_stiffness_rel": Range(-0.5, 0.5, "foam stiffness is an estimate"),
        "floor_damping_rel": Range(-0.5, 0.5, "foam damping is an estimate"),
        "floor_force": Range(0.15, 0.35, "floor irregularity: the 0.3 N issue 19 measured "
                                         "against, either side"),
        "floor_torque": Range(0.0, 0.02, "bumps under the rim tip and turn the wheel"),
        "mocap_latency_offset": Range(-0.005, 0.01, "the bridge's latency is set from one "
                                                    "measurement; Wi-Fi adds a few ms"),
        "mocap_jitter": Range(0.0, 0.005, "network and bridge scheduling"),
        "gyro_bias": Range(-0.005, 0.005, "a MEMS gyro after its start-up calibration "
                                          "(about 0.3 deg/s)"),
        "accel_bias": Range(-0.05, 0.05, "a MEMS accelerometer after calibration"),
    }


def _harsh() -> dict[str, Range]:
    d = _default()
    out: dict[str, Range] = {}
    for k, r in d.items():
        if k == "floor_compliance":
            out[k] = r
            continue
        mid = 0.5 * (r.lo + r.hi) if r.lo < 0 < r.hi else 0.0
        lo, hi = mid + 2.0 * (r.lo - mid), mid + 2.0 * (r.hi - mid)
        if r.lo >= 0:
            lo = r.lo
        if k.endswith("_rel"):
            lo = max(lo, -0.6)  # a relative deviation keeps the quantity positive
        out[k] = Range(lo, hi, "twice default: " + r.reason, spread=2.0 * r.spread)
    return out


PROFILES: dict[str, dict[str, Range]] = {"none": {}, "default": _default(), "harsh": _harsh()}
"""The named profiles (field of :class:`Truth` -> its distribution)."""


def _rng(name: str, seed: int) -> np.random.Generator:
    return np.random.default_rng([seed, zlib.crc32(name.encode())])


def _draw(rng: np.random.Generator, r: Range, default: Any) -> Any:
    if isinstance(default, bool):
        return bool(rng.random() < r.hi)
    if isinstance(default, tuple):
        n = len(default)
        if n == 4:
            common = float(rng.uniform(r.lo, r.hi))
            return tuple(common + float(rng.uniform(-r.spread, r.spread)) for _ in range(4))
        return tuple(float(rng.uniform(r.lo, r.hi)) for _ in range(n))
    return float(rng.uniform(r.lo, r.hi))


def sample(name: str, seed: int) -> Truth:
    """One truth drawn from profile ``name`` with ``seed`` (>= 0): reproducible."""
    if name not in PROFILES:
        raise ValueError(f"no uncertainty profile {name!r} (known: {', '.join(PROFILES)})")
    if seed < 0:
        raise ValueError(f"truth seed must be >= 0 (got {seed})")
    prof = PROFILES[name]
    rng = _rng(name, seed)
    values: dict[str, Any] = {}
    for field, info in Truth.model_fields.items():
        if field in prof:
            values[field] = _draw(rng, prof[field], info.default)
    return Truth(**values, profile=name, seed=seed)


def table(name: str) -> str:
    """Profile ``name`` as a Markdown table (field, range, reason): the README's."""
    prof = PROFILES[name]
    rows = ["| field | range | per rotor | reason |", "|---|---|---|---|"]
    for field, r in prof.items():
        rng = "on" if field == "floor_compliance" else f"{r.lo:+g} .. {r.hi:+g}"
        spread = f"+-{r.spread:g}" if r.spread else ""
        rows.append(f"| `{field}` | {rng} | {spread} | {r.reason} |")
    return "\n".join(rows)


def with_truth(cfg: Config, truth: Truth) -> Config:
    """``cfg`` with ``truth`` as its ``[fakes.truth]`` (the controllers' view unchanged)."""
    return cfg.model_copy(update={"fakes": cfg.fakes.model_copy(update={"truth": truth})})
