"""Rotor calibration from an ArduPilot DataFlash log: Eq. 2 (DShot -> speed) and k_f.

Pure: reads a ``.bin`` with pymavlink's DFReader, pairs each motor output (``RCOU.Cn`` PWM,
converted to the DShot value ArduPilot sends) with the matching ``ESC`` RPM (mechanical
rev/min -> rad/s), keeps samples where the output has been steady long enough for the rotor
to follow, and fits p1..p3 with :func:`rqd.controllers.dshot.fit_dshot`. k_f comes from hover
segments (``CTUN`` climb rate near zero, ``ATT`` near level, in the air): four rotors carry
m g, so k_f = m g / (cos(roll) cos(pitch) sum w_i^2).

ArduPilot's PWM -> DShot mapping (../shared/spec/protocols.md) lives here, the one place that
decodes logs; the fake flight controller uses the same functions to produce them.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rqd.config.vehicle import DShot, Vehicle
from rqd.controllers.dshot import (
    DSHOT_MAX,
    DSHOT_MIN,
    fit_dshot,
    from_3d,
)
from rqd.drivers.pwm import dshot_from_pwm

F64 = NDArray[np.float64]
I64 = NDArray[np.int64]

RPM_TO_RAD_S = 2.0 * math.pi / 60.0
DATAFLASH_MAGIC = bytes([0xA3, 0x95, 0x80])
AIRBORNE_ALT = 0.1  # m above home (CTUN.Alt): above it a sample counts as in the air
MIN_LEVELS = 3


def throttle_from_pwm(cfg: DShot, pwm: ArrayLike, reversible: ArrayLike) -> tuple[F64, NDArray[
        np.bool_]]:
    """Normal-mode throttle U (48..2047, 0 = stop) and reversed flag for logged PWM values."""
    d = dshot_from_pwm(pwm, reversible)
    rev = np.broadcast_to(np.asarray(reversible, dtype=bool), d.shape)
    u3, r3 = from_3d(cfg, d)
    u = np.where(rev, u3, d.astype(float))
    return u, np.where(rev, r3, False)


# --- the calibration ----------------------------------------------------------------------

class CalibrationError(ValueError):
    """A log that cannot be calibrated from, with the reason."""


@dataclass(frozen=True)
class RotorCalibration:
    """Result of :func:`calibrate_rotors`."""

    p1: float
    p2: float
    p3: float
    residual_rms: float
    """RMS speed residual of the Eq. 2 fit [rad/s]."""
    r_squared: float
    samples: int
    """(DShot, speed) pairs used by the fit."""
    samples_per_rotor: tuple[int, ...]
    samples_total: int
    """Pairs seen before the steadiness filter."""
    reversed_samples: int
    """Pairs in reversed spin (left out of the forward fit)."""
    ground_only: bool
    """True when the fit used only samples on the ground (see calibrate_rotors)."""
    k_f: float | None
    """Thrust coefficient from hover [N/(rad/s)^2], None without a hover segment."""
    hover_samples: int
    hover_seconds: float
    k_f_note: str
    throttle_range: tuple[float, float]
    residuals: tuple[float, ...] = field(repr=False, default=())

    def toml(self, vehicle: Vehicle | None = None) -> str:
        """The config sections to paste into the vehicle file."""
        band = vehicle.dshot.forward_band if vehicle is not None else "high"
        lines = ["[vehicle.dshot]",
                 f"p1 = {self.p1:.6e}                # calibrated, rad/s per DShot^2",
                 f"p2 = {self.p2:.6f}                # calibrated, rad/s per DShot",
                 f"p3 = {self.p3:.4f}                # calibrated, rad/s",
                 f'forward_band = "{band}"']
        if self.k_f is not None:
            lines += ["", "[vehicle.rotor]",
                      f"k_f = {self.k_f:.4e}            # calibrated from "
                      f"{self.hover_seconds:.1f} s of hover, N/(rad/s)^2"]
        return "\n".join(lines) + "\n"


def _check_dataflash(path: Path) -> None:
    try:
        with open(path, "rb") as f:
            head = f.read(3)
    except FileNotFoundError:
        raise CalibrationError(f"{path}: file not found") from None
    except OSError as e:
        raise CalibrationError(f"{path}: cannot read: {e}") from None
    if head != DATAFLASH_MAGIC:
        raise CalibrationError(f"{path}: not a DataFlash .bin log (it does not start with an "
                               "FMT record, 0xA3 0x95 0x80)")


def _load(path: Path) -> dict[str, list[dict[str, float]]]:
    """Read the message types calibration needs, as lists of column dicts."""
    import contextlib
    import io

    from pymavlink import DFReader

    want = ["RCOU", "ESC", "ATT", "CTUN", "PARM", "MODE"]
    out: dict[str, list[dict[str, float]]] = {k: [] for k in want}
    # DFReader reports bad bytes on stderr; keep them out of the CLI's output
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(err):
            log = DFReader.DFReader_binary(str(path), zero_time_base=True)
            while True:
                m = log.recv_match(type=want)
                if m is None:
                    break
                out[m.get_type()].append(m.to_dict())
    except Exception as e:  # DFReader raises assorted errors on damaged files
        raise CalibrationError(f"{path}: unreadable DataFlash log ({type(e).__name__}: {e})"
                               ) from None
    return out


def _steady(t: F64, values: F64, settle: float, tol: float) -> NDArray[np.bool_]:
    """True where ``values`` stayed within ``tol`` of the current value for ``settle`` s."""
    n = t.size
    ok = np.zeros(n, dtype=bool)
    bad = np.zeros(n, dtype=bool)
    for k in range(1, n):
        dt = t[k:] - t[:-k]
        within = np.abs(values[k:] - values[:-k]) <= tol
        bad[k:] |= (dt < settle) & ~within
        reach = dt >= settle
        ok[k:] |= reach & within
        bad[k:] |= reach & ~within & ~ok[k:]
        if dt.min() >= settle:
            break
    return ok & ~bad


def calibrate_rotors(path: str | Path, vehicle: Vehicle, *, rotors: int = 4,
                     settle: float = 0.15, pwm_tol: int = 0) -> RotorCalibration:
    """Fit Eq. 2 and estimate k_f from a DataFlash log (see the module docstring).

    ``settle`` [s]: how long a motor output must have been steady (within ``pwm_tol`` us)
    before its ESC RPM counts. Raises CalibrationError naming what is missing or wrong.
    """
    try:
        return _calibrate_rotors(path, vehicle, rotors=rotors, settle=settle, pwm_tol=pwm_tol)
    except KeyError as e:  # a damaged FMT: a message without a field it must have
        raise CalibrationError(f"{path}: a logged message lacks its field {e.args[0]!r} (a "
                               "damaged or foreign FMT definition?)") from None


def _calibrate_rotors(path: str | Path, vehicle: Vehicle, *, rotors: int,
                      settle: float, pwm_tol: int) -> RotorCalibration:
    p = Path(path)
    _check_dataflash(p)
    data = _load(p)
    missing = [k for k in ("RCOU", "ESC") if not data[k]]
    if missing:
        raise CalibrationError(f"{p}: the log has no {' and no '.join(missing)} messages; "
                               "calibration needs motor outputs (RCOU) and ESC telemetry "
                               "(ESC) logged together")
    params = {str(m["Name"]): float(m["Value"]) for m in data["PARM"]}
    mask = int(params.get("SERVO_BLH_3DMASK", 0))
    t_rc, pwm = _outputs(data, rotors)
    airborne_at = _airborne(data)
    per = [_rotor_samples(data["ESC"], i, t_rc, pwm[:, i], bool(mask >> i & 1), vehicle,
                          settle, pwm_tol, airborne_at) for i in range(rotors)]
    us, ws, airs = [r.u for r in per], [r.w for r in per], [r.air for r in per]
    if not any(x.size for x in us):
        raise CalibrationError(f"{p}: no steady forward-spinning samples: every RCOU output "
                               f"changed within {settle} s or the rotors never ran")
    use_ground, sel = _fit_selection(us, airs)
    u_all = np.concatenate([u[m] for u, m in zip(us, sel, strict=True)])
    w_all = np.concatenate([w[m] for w, m in zip(ws, sel, strict=True)])
    try:
        fit = fit_dshot(u_all, w_all)
    except ValueError as e:
        raise CalibrationError(f"{p}: {e}") from None
    pred = fit.p1 * u_all**2 + fit.p2 * u_all + fit.p3
    k_f, n_h, sec_h, note = _hover_k_f(data, vehicle, rotors)
    return RotorCalibration(p1=fit.p1, p2=fit.p2, p3=fit.p3, residual_rms=fit.residual_rms,
                            r_squared=fit.r_squared, samples=fit.samples,
                            samples_per_rotor=tuple(int(m.sum()) for m in sel),
                            samples_total=sum(r.total for r in per),
                            reversed_samples=sum(r.reversed for r in per),
                            ground_only=bool(use_ground),
                            k_f=k_f, hover_samples=n_h, hover_seconds=sec_h, k_f_note=note,
                            throttle_range=(float(u_all.min()), float(u_all.max())),
                            residuals=tuple(float(x) for x in (w_all - pred)))


def _outputs(data: dict[str, list[dict[str, float]]], rotors: int) -> tuple[F64,
                                                                          NDArray[np.int64]]:
    """RCOU in time order: times [s] and each rotor's output [us], (n,) and (n, rotors)."""
    rc = data["RCOU"]
    t_rc = np.array([m["TimeUS"] for m in rc], dtype=float) * 1e-6
    order = np.argsort(t_rc, kind="stable")
    pwm = np.array([[m.get(f"C{i + 1}", 0) for i in range(rotors)] for m in rc],
                   dtype=np.int64)[order]
    return t_rc[order], pwm


@dataclass(frozen=True)
class _RotorSamples:
    """One rotor's usable samples: throttle [-], speed [rad/s], in the air; the ESC samples
    matched to an output, and those of them spinning in reverse."""

    u: F64
    w: F64
    air: NDArray[np.bool_]
    total: int = 0
    reversed: int = 0


def _rotor_samples(esc_log: list[dict[str, float]], i: int, t_rc: F64,
                   pwm_i: NDArray[np.int64], three_d: bool, vehicle: Vehicle, settle: float,
                   pwm_tol: int, airborne_at: Callable[[F64], NDArray[np.bool_]]
                   ) -> _RotorSamples:
    """Rotor ``i``'s ESC RPM samples at a steady forward output (``three_d``: its output is
    reversible, SERVO_BLH_3DMASK)."""
    esc = [m for m in esc_log if int(m.get("Instance", -1)) == i]
    if not esc:
        return _RotorSamples(np.zeros(0), np.zeros(0), np.zeros(0, dtype=bool))
    t_e = np.array([m["TimeUS"] for m in esc], dtype=float) * 1e-6
    rpm = np.array([m["RPM"] for m in esc], dtype=float)
    idx = np.searchsorted(t_rc, t_e, side="right") - 1
    valid = idx >= 0
    t_e, rpm, idx = t_e[valid], rpm[valid], idx[valid]
    keep = _steady(t_rc, pwm_i.astype(float), settle, pwm_tol)[idx]
    u, rev = throttle_from_pwm(vehicle.dshot, pwm_i[idx], three_d)
    reversed_n = int(np.sum(keep & rev & (u >= DSHOT_MIN)))
    keep &= ~rev & (u >= DSHOT_MIN) & np.isfinite(rpm) & (rpm > 0)
    return _RotorSamples(u[keep], rpm[keep] * RPM_TO_RAD_S, airborne_at(t_e[keep]),
                         int(t_e.size), reversed_n)


def _fit_selection(us: list[F64], airs: list[NDArray[np.bool_]]
                   ) -> tuple[bool, list[NDArray[np.bool_]]]:
    """(ground only, per rotor the samples to fit).

    In the air the loops dither the outputs faster than RCOU is logged, so a logged PWM is
    one sample of an output whose average differs by up to one PWM step; samples on the
    ground (a motor sweep) do not have that bias. Fit the ground samples when they cover
    enough of the range, else everything."""
    ground = [~a for a in airs]
    g_u = np.concatenate([u[g] for u, g in zip(us, ground, strict=True)])
    use_ground = bool(np.unique(g_u).size >= MIN_LEVELS and (
        np.ptp(g_u) >= 0.25 * (DSHOT_MAX - DSHOT_MIN)))
    return use_ground, ground if use_ground else [np.ones(u.size, dtype=bool) for u in us]


def _airborne(data: dict[str, list[dict[str, float]]]) -> Callable[[F64], NDArray[np.bool_]]:
    """A test "was the vehicle in the air at these times" from CTUN.Alt (> 0.1 m above home);
    without CTUN everything counts as on the ground."""
    ctun = data["CTUN"]
    if not ctun:
        return lambda t: np.zeros(np.asarray(t).size, dtype=bool)
    t_c = np.array([m["TimeUS"] for m in ctun], dtype=float) * 1e-6
    alt = np.array([m.get("Alt", 0.0) for m in ctun], dtype=float)
    order = np.argsort(t_c, kind="stable")
    t_c, alt = t_c[order], alt[order]

    def at(t: F64) -> NDArray[np.bool_]:
        k = np.clip(np.searchsorted(t_c, np.asarray(t), side="right") - 1, 0, t_c.size - 1)
        return np.asarray(alt[k] > AIRBORNE_ALT)

    return at


def _hover_k_f(data: dict[str, list[dict[str, float]]], vehicle: Vehicle,
               rotors: int) -> tuple[float | None, int, float, str]:
    ctun, att = data["CTUN"], data["ATT"]
    if not ctun or not att:
        return None, 0, 0.0, "no CTUN/ATT messages: k_f not estimated"
    t_c = np.array([m["TimeUS"] for m in ctun], dtype=float) * 1e-6
    alt = np.array([m["Alt"] for m in ctun], dtype=float)
    crt = np.array([m["CRt"] for m in ctun], dtype=float)
    t_a = np.array([m["TimeUS"] for m in att], dtype=float) * 1e-6
    roll = np.radians([m["Roll"] for m in att])
    pitch = np.radians([m["Pitch"] for m in att])
    times, w2, full = _speed_squared(data["ESC"], rotors)
    ic = np.clip(np.searchsorted(t_c, times, side="right") - 1, 0, t_c.size - 1)
    ia = np.clip(np.searchsorted(t_a, times, side="right") - 1, 0, t_a.size - 1)
    level = (np.abs(roll[ia]) < math.radians(5)) & (np.abs(pitch[ia]) < math.radians(5))
    calm = (np.abs(crt[ic]) < 0.05) & (alt[ic] > 0.3)
    good = _lasting(full & level & calm, times, 1.0)  # require 1 s of continuous hover
    n = int(good.sum())
    if n == 0:
        return None, 0, 0.0, "no hover segment (1 s level, climb rate < 0.05 m/s, above " \
                             "0.3 m): k_f not estimated"
    tilt = np.cos(roll[ia[good]]) * np.cos(pitch[ia[good]])
    k_f = vehicle.weight / float(np.mean(w2[good] * tilt))
    secs = float(np.sum(np.diff(times)[good[:-1]])) if times.size > 1 else 0.0
    return k_f, n, secs, f"from {n} samples of hover, thrust = m g / 4 per rotor"


def _speed_squared(esc: list[dict[str, float]], rotors: int) -> tuple[F64, F64,
                                                                       NDArray[np.bool_]]:
    """One row per ESC time stamp [s]: the sum of the rotors' squared speeds [rad^2/s^2]
    and whether every rotor reported at that stamp."""
    t_e = np.array([m["TimeUS"] for m in esc], dtype=float) * 1e-6
    inst = np.array([m["Instance"] for m in esc], dtype=int)
    rpm = np.array([m["RPM"] for m in esc], dtype=float)
    times = np.unique(t_e)
    w2 = np.zeros(times.size)
    count = np.zeros(times.size, dtype=int)
    pos = np.searchsorted(times, t_e)
    for k in range(rotors):
        sel = inst == k
        w2[pos[sel]] += (rpm[sel] * RPM_TO_RAD_S) ** 2
        count[pos[sel]] += 1
    return times, w2, count == rotors


def _lasting(ok: NDArray[np.bool_], times: F64, least: float) -> NDArray[np.bool_]:
    """``ok`` only in runs of consecutive samples spanning at least ``least`` s."""
    good = np.zeros_like(ok)
    start = None
    for i in range(ok.size + 1):
        if i < ok.size and ok[i]:
            if start is None:
                start = i
            continue
        if start is not None and times[i - 1] - times[start] >= least:
            good[start:i] = True
        start = None
    return good
