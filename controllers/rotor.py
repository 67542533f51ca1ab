"""Rotor thrust and drag torque from speed, Eq. 1, in both spin directions.

Signed convention: a rotor speed w > 0 spins forward (thrust F = k_f w^2 along body +z),
w < 0 spins reversed in DShot 3D mode (F = -k_f,rev w^2). Drag torque magnitude is k_m w^2 in
either direction (the reversed coefficient is not known better than that).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rqd.config.vehicle import Rotor

F64 = NDArray[np.float64]


def thrust(rotor: Rotor, omega: ArrayLike) -> F64:
    """Signed thrust [N] from signed rotor speed [rad/s] (Eq. 1)."""
    w = np.asarray(omega, dtype=float)
    out: F64 = np.where(w >= 0, rotor.k_f * w * w, -rotor.k_f_rev * w * w)
    return out


def drag_torque(rotor: Rotor, omega: ArrayLike) -> F64:
    """Signed drag torque magnitude [N m], sign of the speed: k_m w |w| (Eq. 1)."""
    w = np.asarray(omega, dtype=float)
    out: F64 = rotor.k_m * w * np.abs(w)
    return out


@dataclass(frozen=True)
class SpeedDemand:
    """Rotor speeds for a thrust demand, and which demands had to be clipped."""

    omega: F64
    """Signed rotor speed [rad/s]."""
    saturated: NDArray[np.bool_]
    """True where the thrust demand lay outside the rotor's limits."""
    thrust: F64
    """The thrust that the returned speed actually gives [N]."""


def clip_thrust(rotor: Rotor, f: ArrayLike) -> tuple[F64, NDArray[np.bool_]]:
    """Clip signed thrust demands [N] to [-thrust_rev_max, thrust_max]; flag the clipped."""
    fa = np.asarray(f, dtype=float)
    clipped = np.clip(fa, -rotor.thrust_rev_max, rotor.thrust_max)
    return clipped, ~np.isclose(clipped, fa, rtol=0.0, atol=1e-12)


def speed_for_thrust(rotor: Rotor, f: ArrayLike) -> SpeedDemand:
    """Inverse of Eq. 1: signed speed [rad/s] for signed thrust [N], saturation reported."""
    fa = np.nan_to_num(np.asarray(f, dtype=float), nan=0.0)
    clipped, sat = clip_thrust(rotor, fa)
    w = np.where(clipped >= 0, np.sqrt(np.maximum(clipped, 0) / rotor.k_f),
                 -np.sqrt(np.maximum(-clipped, 0) / rotor.k_f_rev))
    return SpeedDemand(omega=w, saturated=sat | ~np.isfinite(np.asarray(f, dtype=float)),
                       thrust=clipped)


def hover_speed(rotor: Rotor, weight: float) -> float:
    """Rotor speed [rad/s] at which four rotors carry ``weight`` [N]."""
    return float(np.sqrt(weight / 4.0 / rotor.k_f))
