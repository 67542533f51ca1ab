"""DShot throttle <-> rotor speed, Eq. 2, 3D-mode bands and the p1..p3 fit.

Eq. 2: w = p1 U^2 + p2 U + p3, U the DShot throttle value in 48..2047, w in rad/s.
In 3D (bidirectional) mode the throttle range splits into two bands, 48..1047 and 1048..2047,
each running from slow to fast; the forward band is a config value. Inside a band the band
position maps linearly onto the full 48..2047 range before Eq. 2 applies (the ESC's 3D
throttle has half the resolution).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rqd.config.vehicle import DShot

F64 = NDArray[np.float64]

DSHOT_STOP = 0
DSHOT_MIN = 48
DSHOT_MAX = 2047
BAND_LOW = (48, 1047)
BAND_HIGH = (1048, 2047)
BAND_SPAN = 999  # steps inside one 3D band


def speed_from_dshot(cfg: DShot, u: ArrayLike) -> F64:
    """Rotor speed [rad/s] from DShot throttle (Eq. 2); 0 for U < 48 (stop/commands)."""
    ua = np.asarray(u, dtype=float)
    w = cfg.p1 * ua * ua + cfg.p2 * ua + cfg.p3
    return np.where(ua >= DSHOT_MIN, np.maximum(w, 0.0), 0.0)


def u_peak(cfg: DShot) -> float:
    """Throttle where Eq. 2 stops rising (the end of the monotonic branch), within 48..2047."""
    if cfg.p1 < 0:
        return float(min(DSHOT_MAX, -cfg.p2 / (2 * cfg.p1)))
    return float(DSHOT_MAX)


def speed_max(cfg: DShot) -> float:
    """Highest speed [rad/s] DShot can command on the monotonic branch."""
    return float(speed_from_dshot(cfg, u_peak(cfg)))


@dataclass(frozen=True)
class DShotDemand:
    """DShot values for a speed demand and whether they were clamped."""

    value: NDArray[np.int64]
    saturated: NDArray[np.bool_]


def dshot_from_speed(cfg: DShot, omega: ArrayLike) -> DShotDemand:
    """Inverse of Eq. 2 on its monotonic branch, clamped to 48..2047 (0 for zero speed).

    Returns the rounded throttle and a flag where the speed lay outside what DShot reaches.
    """
    w = np.abs(np.nan_to_num(np.asarray(omega, dtype=float), nan=0.0))
    lo_w = float(speed_from_dshot(cfg, DSHOT_MIN))
    hi_u = u_peak(cfg)
    hi_w = speed_max(cfg)
    wc = np.clip(w, lo_w, hi_w)
    if abs(cfg.p1) < 1e-15:
        u = (wc - cfg.p3) / cfg.p2
    else:
        disc = np.maximum(cfg.p2 * cfg.p2 - 4 * cfg.p1 * (cfg.p3 - wc), 0.0)
        # the root on the rising branch
        u = (-cfg.p2 + np.sqrt(disc)) / (2 * cfg.p1)
    u = np.clip(np.rint(u), DSHOT_MIN, np.floor(hi_u))
    sat = (w > hi_w * (1 + 1e-9)) | ((w > 0) & (w < lo_w * (1 - 1e-9)))
    out = np.where(w > 0, u, DSHOT_STOP).astype(np.int64)
    return DShotDemand(value=out, saturated=sat)


def to_3d(cfg: DShot, u: ArrayLike, reverse: ArrayLike) -> NDArray[np.int64]:
    """Map normal-mode throttle (48..2047) and a direction onto a 3D-band value; 0 stays 0."""
    ua = np.asarray(u, dtype=float)
    rev = np.asarray(reverse, dtype=bool)
    pos = np.rint((np.clip(ua, DSHOT_MIN, DSHOT_MAX) - DSHOT_MIN) * BAND_SPAN
                  / (DSHOT_MAX - DSHOT_MIN))
    fwd_high = cfg.forward_band == "high"
    use_high = np.where(rev, not fwd_high, fwd_high)
    v = np.where(use_high, BAND_HIGH[0] + pos, BAND_LOW[0] + pos)
    return np.where(ua >= DSHOT_MIN, v, 0).astype(np.int64)


def from_3d(cfg: DShot, v: ArrayLike) -> tuple[F64, NDArray[np.bool_]]:
    """Inverse of :func:`to_3d`: (normal-mode throttle, reversed flag) from a 3D value."""
    va = np.asarray(v, dtype=float)
    high = va >= BAND_HIGH[0]
    pos = np.where(high, va - BAND_HIGH[0], va - BAND_LOW[0])
    u = DSHOT_MIN + pos * (DSHOT_MAX - DSHOT_MIN) / BAND_SPAN
    rev = np.where(high, cfg.forward_band != "high", cfg.forward_band == "high")
    return np.where(va >= DSHOT_MIN, u, 0.0), np.asarray(rev & (va >= DSHOT_MIN))


@dataclass(frozen=True)
class DShotFit:
    """Least-squares fit of Eq. 2."""

    p1: float
    p2: float
    p3: float
    residual_rms: float
    """RMS of speed residuals [rad/s]."""
    r_squared: float
    samples: int


def fit_dshot(u: ArrayLike, omega: ArrayLike) -> DShotFit:
    """Fit p1..p3 of Eq. 2 to (DShot throttle, speed [rad/s]) samples by least squares.

    Samples with U < 48 (stopped or commands) are ignored. Raises ValueError when fewer than
    three usable samples or fewer than three distinct throttle values remain.
    """
    ua = np.asarray(u, dtype=float).ravel()
    wa = np.asarray(omega, dtype=float).ravel()
    if ua.shape != wa.shape:
        raise ValueError(f"u and omega differ in length ({ua.size} vs {wa.size})")
    keep = (ua >= DSHOT_MIN) & (ua <= DSHOT_MAX) & np.isfinite(ua) & np.isfinite(wa)
    ua, wa = ua[keep], wa[keep]
    if ua.size < 3 or np.unique(ua).size < 3:
        raise ValueError(f"need at least 3 samples at 3 distinct throttle values in "
                         f"{DSHOT_MIN}..{DSHOT_MAX}, got {ua.size} samples at "
                         f"{np.unique(ua).size} values")
    # scale U for conditioning
    s = DSHOT_MAX
    a = np.column_stack([(ua / s) ** 2, ua / s, np.ones_like(ua)])
    coef, *_ = np.linalg.lstsq(a, wa, rcond=None)
    pred = a @ coef
    res = wa - pred
    ss_tot = float(np.sum((wa - wa.mean()) ** 2))
    r2 = 1.0 - float(np.sum(res * res)) / ss_tot if ss_tot > 0 else 0.0
    return DShotFit(p1=float(coef[0] / s**2), p2=float(coef[1] / s), p3=float(coef[2]),
                    residual_rms=float(np.sqrt(np.mean(res * res))), r_squared=r2,
                    samples=int(ua.size))
