"""The small interface every controller in rqd.controllers shares.

A controller is pure numerics: it keeps only its own internal state (integrators, the previous
solution), takes time as an argument and never raises inside the loop. ``compute`` always
returns a command that is safe to send, and a :class:`Status` that says whether it is the
command the controller wanted and, if not, why.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol, TypeVar

import numpy as np
from numpy.typing import ArrayLike

M_contra = TypeVar("M_contra", contravariant=True)
R_contra = TypeVar("R_contra", contravariant=True)
C_co = TypeVar("C_co", covariant=True)
S_contra = TypeVar("S_contra", contravariant=True)


@dataclass(frozen=True)
class Status:
    """Outcome of one controller step.

    ok: the command is the controller's own answer (False: a fallback, see ``reason``).
    reason: "ok" or a short, human-readable cause ("solver: max_iter_reached", "bad input: ...").
    solve_time_s: time the numerical solver reported for this step [s] (0 for closed forms).
    iterations: solver iterations (0 for closed forms).
    saturated: names of the limits the command hit ("accel", "yaw_rate", "rotor2", ...); empty
    when nothing saturated. Saturation is reported here, never hidden.
    """

    ok: bool = True
    reason: str = "ok"
    solve_time_s: float = 0.0
    iterations: int = 0
    saturated: tuple[str, ...] = field(default_factory=tuple)

    @property
    def any_saturated(self) -> bool:
        """True when some limit was hit."""
        return bool(self.saturated)


class Controller(Protocol[S_contra, M_contra, R_contra, C_co]):
    """reset(state) then compute(measurement, reference, t) -> (command, status), t in s."""

    def reset(self, state: S_contra) -> None:
        """Forget the past and start from ``state``."""
        ...

    def compute(self, measurement: M_contra, reference: R_contra,
                t: float) -> tuple[C_co, Status]:
        """One step at time ``t`` [s]; never raises."""
        ...


def wrap_angle(a: float) -> float:
    """Angle wrapped to [-pi, pi) [rad]."""
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def all_finite(*values: ArrayLike) -> bool:
    """True when every number in every argument is finite."""
    return all(bool(np.all(np.isfinite(np.asarray(v, dtype=float)))) for v in values)
