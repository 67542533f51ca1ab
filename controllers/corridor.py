"""Corridor (gap) constraints for the rolling MPC: experiment 4's tunnel as half-planes.

Upright, the footprint is ``width_rolling`` wide and one wheel diameter long. With a yaw error
psi against the corridor axis its half-width is R_w |sin psi| + (w/2) cos psi (vehicle.md,
gap geometry), which must stay below W/2 - |d| (d: lateral offset of the centre from the
axis). Since |sin psi| <= |psi| and cos psi <= 1, the linear inequality

    |d| + R_w |psi| <= W/2 - w/2 - margin

implies the exact one; its four sign combinations are the four half-planes per horizon step
(18 cm tunnel, 12 cm vehicle, 5 mm margin: |d| + 0.18 |psi| <= 0.025 m, i.e. +-8 deg at the
centre). The yaw in the rows is taken modulo pi (the footprint is symmetric), so the vehicle
may drive through either way. A step whose reference point lies outside the corridor's length
(extended by R_w at both ends, where the footprint already reaches in) gets inactive rows.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray
from pydantic import BaseModel, ConfigDict, Field

from rqd.config.vehicle import Vehicle
from rqd.controllers.paths import Point

F64 = NDArray[np.float64]
ROWS = 4  # half-planes per horizon step


class CorridorSpec(BaseModel):
    """A straight corridor: centre line from ``start`` to ``end`` [m], inner ``width`` [m]."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    start: Point
    end: Point
    width: float = Field(..., gt=0, le=100, description="Wall-to-wall width [m]")

    @property
    def axis(self) -> tuple[float, float, float, float]:
        """(unit x, unit y, heading [rad], length [m]) of the centre line."""
        dx, dy = self.end[0] - self.start[0], self.end[1] - self.start[1]
        n = math.hypot(dx, dy)
        if n < 1e-9:
            return 1.0, 0.0, 0.0, 0.0
        return dx / n, dy / n, math.atan2(dy, dx), n


@dataclass(frozen=True)
class HalfPlanes:
    """Rows G x <= h on the world state x = [p_x, p_y, v, yaw] for each of n steps.

    G: (n, ROWS, 4); h: (n, ROWS); active: (n,) False where the rows do not apply.
    """

    g: F64
    h: F64
    active: NDArray[np.bool_]


def usable_half_width(spec: CorridorSpec, vehicle: Vehicle, margin: float) -> float:
    """W/2 - w/2 - margin [m]: the budget for |d| + R_w |psi|."""
    return spec.width / 2 - vehicle.geometry.width_rolling / 2 - margin


def halfplanes(spec: CorridorSpec, vehicle: Vehicle, margin: float, x_ref: F64) -> HalfPlanes:
    """The corridor's rows at each reference state of ``x_ref`` (n, 4)."""
    ux, uy, psi_c, length = spec.axis
    nx, ny = -uy, ux
    rw = vehicle.geometry.wheel_radius
    m = usable_half_width(spec, vehicle, margin)
    n = x_ref.shape[0]
    # corridor heading on the reference's branch, modulo pi
    psi_b = psi_c + math.pi * np.round((x_ref[:, 3] - psi_c) / math.pi)
    d0 = nx * spec.start[0] + ny * spec.start[1]
    g = np.zeros((n, ROWS, 4))
    h = np.zeros((n, ROWS))
    for r, (sd, sp) in enumerate(((1, 1), (1, -1), (-1, 1), (-1, -1))):
        g[:, r, 0] = sd * nx
        g[:, r, 1] = sd * ny
        g[:, r, 3] = sp * rw
        h[:, r] = m + sd * d0 + sp * rw * psi_b
    along = (x_ref[:, 0] - spec.start[0]) * ux + (x_ref[:, 1] - spec.start[1]) * uy
    active = (along >= -rw) & (along <= length + rw) & (m > 0)
    return HalfPlanes(g=g, h=h, active=active)


def footprint_half_width(vehicle: Vehicle, yaw_error: float) -> float:
    """Exact half-width [m] of the upright footprint across an axis, yaw error in rad."""
    return (vehicle.geometry.wheel_radius * abs(math.sin(yaw_error))
            + vehicle.geometry.width_rolling / 2 * abs(math.cos(yaw_error)))


def clearance(spec: CorridorSpec, vehicle: Vehicle, x: float, y: float, yaw: float) -> float:
    """Smallest distance [m] from the footprint to a wall (negative: overlap)."""
    ux, uy, psi_c, _ = spec.axis
    d = (x - spec.start[0]) * -uy + (y - spec.start[1]) * ux
    return float(spec.width / 2 - abs(d) - footprint_half_width(vehicle, yaw - psi_c))


def inside(spec: CorridorSpec, vehicle: Vehicle, x: float, y: float) -> bool:
    """True when the footprint's centre is within the corridor's length (+ R_w each end)."""
    ux, uy, _, length = spec.axis
    along = (x - spec.start[0]) * ux + (y - spec.start[1]) * uy
    rw = vehicle.geometry.wheel_radius
    return bool(-rw <= along <= length + rw)


REFERENCE_SHARE = 0.5  # share of the lateral budget a projected reference may use


def project_reference(spec: CorridorSpec, vehicle: Vehicle, margin: float, x_ref: F64,
                      lead_in: float = 0.4) -> F64:
    """x_ref (n, 4) with the positions of steps inside the corridor moved laterally into it.

    A reference the rows forbid makes the QP fight its own constraints (degenerate and slow
    for ADMM), and a vehicle that enters off-centre cannot recover: turning toward the axis
    first costs R_w |psi| of the budget. So the reference's lateral offset is clipped to
    REFERENCE_SHARE of the budget its yaw leaves, blended in smoothly over ``lead_in`` [m]
    before the entry (and after the exit), and the rows guard the rest.
    """
    ux, uy, psi_c, length = spec.axis
    nx, ny = -uy, ux
    rw = vehicle.geometry.wheel_radius
    m = usable_half_width(spec, vehicle, margin)
    rel = x_ref[:, 3] - psi_c
    rel = rel - math.pi * np.round(rel / math.pi)
    allow = np.maximum(REFERENCE_SHARE * (m - rw * np.abs(rel)), 0.0)
    d = (x_ref[:, 0] - spec.start[0]) * nx + (x_ref[:, 1] - spec.start[1]) * ny
    along = (x_ref[:, 0] - spec.start[0]) * ux + (x_ref[:, 1] - spec.start[1]) * uy
    # blend: 1 inside [-R_w, L + R_w], falling to 0 over lead_in outside it
    gap = np.maximum(np.maximum(-rw - along, along - length - rw), 0.0)
    blend = np.where(gap < lead_in, 0.5 * (1 + np.cos(np.pi * gap / max(lead_in, 1e-9))), 0.0)
    shift = blend * (np.clip(d, -allow, allow) - d)
    out = x_ref.copy()
    out[:, 0] += shift * nx
    out[:, 1] += shift * ny
    return out
