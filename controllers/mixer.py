"""X-frame geometry, the flight mixer (Eq. 4 for an X) and the rolling wrench (Eq. 9).

Body frame FLU (x forward, y left, z up along the thrust); lever arm a = sqrt(2) D / 4.
Rotors in the paper's numbering: 1 front-left (+a, +a), 2 front-right (+a, -a),
3 back-right (-a, -a), 4 back-left (-a, +a). 1 and 3 spin counter-clockwise, 2 and 4
clockwise (config ``rotor.spin``), which reproduces Eq. 4's U4 = tau2 + tau4 - tau1 - tau3.
The paper prints the "+" mixer with lever D/2; the frame is an X, so the lever is a.
Rotors 1 and 4 (the +y side) lift in a transition (Eq. 6), pivoting on the rim at y = -R_w.

Upright (rolling), body y points up, body x along the rolling direction and body z sideways
(world -y of the heading frame). A thrust F_i then pushes sideways at height R_w + y_i.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rqd.config.vehicle import Vehicle

F64 = NDArray[np.float64]


def rotor_positions(vehicle: Vehicle) -> F64:
    """(4, 2) rotor positions [m] in the body x-y plane."""
    a = vehicle.geometry.arm
    return np.array([[a, a], [a, -a], [-a, -a], [-a, a]])


def mixer_matrix(vehicle: Vehicle) -> F64:
    """M with [U1, tau_x, tau_y, tau_z] = M @ [F1..F4] for forward thrusts (Eq. 4, X frame).

    U1 total thrust [N]; tau_x roll, tau_y pitch, tau_z yaw moments [N m] in FLU. The yaw row
    uses the drag-to-thrust ratio k_m / k_f of forward-spinning rotors.
    """
    p = rotor_positions(vehicle)
    kappa = vehicle.rotor.k_m / vehicle.rotor.k_f
    spin = np.asarray(vehicle.rotor.spin, dtype=float)
    return np.vstack([np.ones(4), p[:, 1], -p[:, 0], -spin * kappa])


def mix(vehicle: Vehicle, thrusts: ArrayLike) -> F64:
    """[U1, tau_x, tau_y, tau_z] from four forward thrusts [N]."""
    out: F64 = mixer_matrix(vehicle) @ np.asarray(thrusts, dtype=float)
    return out


def unmix(vehicle: Vehicle, wrench: ArrayLike) -> F64:
    """Four thrusts [N] that produce [U1, tau_x, tau_y, tau_z] (inverse of Eq. 4)."""
    out: F64 = np.linalg.solve(mixer_matrix(vehicle), np.asarray(wrench, dtype=float))
    return out


def rolling_wrench(vehicle: Vehicle, thrusts: ArrayLike) -> F64:
    """[yaw torque, lateral force, tipping moment] from signed thrusts while upright.

    yaw torque [N m] about the world vertical, positive counter-clockwise: -sum x_i F_i
    (Eq. 9: magnitude (F1 + F2 - F3 - F4) a; with this layout a positive Eq. 9 couple turns
    clockwise). Lateral force [N] along the vehicle's left: -sum F_i. Tipping moment [N m] about
    the rolling direction at the ground contact: sum (R_w + y_i) F_i.
    """
    f = np.asarray(thrusts, dtype=float)
    p = rotor_positions(vehicle)
    h = vehicle.geometry.wheel_radius + p[:, 1]
    return np.array([-(p[:, 0] @ f), -f.sum(), h @ f])


def eq9_couple(vehicle: Vehicle, thrusts: ArrayLike) -> float:
    """The paper's Eq. 9 couple (F1 + F2 - F3 - F4) sqrt(2) D / 4 [N m], its own sign."""
    f = np.asarray(thrusts, dtype=float)
    return float((f[0] + f[1] - f[2] - f[3]) * vehicle.geometry.arm)
