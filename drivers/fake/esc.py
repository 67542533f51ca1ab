"""What the vehicle's ESCs do with each flight-controller output: PWM -> DShot -> rotor speed.

The flight controller's mixer and scripts set each output as a pulse width [us]; on a DShot
output ArduPilot's HAL turns that width into the DShot value the ESC reads, by the rule of
:mod:`rqd.drivers.pwm` (the one codec), and sends DShot 0 while disarmed, whatever the width.
On a 3D output 1501..2000 us is the low band (DShot 50..1047) and 1499..1000 us the high
band (1049..2047), each from slow to fast; which band spins forward is the ESC's direction
setting (``vehicle.dshot.forward_band``). The ESC then runs the rotor at Eq. 2's speed for the
throttle (``rqd.controllers.dshot``: a 3D band spans the whole of Eq. 2 with half the
resolution). Two ESC properties on top: a dead band at the bottom of each 3D band (throttle
steps read as a stop) and a reversal delay (a 3D ESC asked to change direction brakes to a
stop and holds it this long before it spins the other way).

Pure numerics, no I/O: :func:`dshot_value`, :func:`speed_command` and the small state
machine :class:`Esc` (one per rotor, stepped with the simulation time).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from rqd.config.vehicle import DShot
from rqd.controllers import dshot
from rqd.drivers import pwm as pwm_rule


def dshot_value(pwm: int, *, reversible: bool, armed: bool) -> int:
    """The DShot value ArduPilot's ChibiOS HAL sends for an output width ``pwm`` [us].

    ``reversible``: the output is in ``SERVO_BLH_3DMASK`` (DShot 3D); ``armed``: the
    vehicle is armed (the HAL sends 0 while disarmed). 0 is a stop; 48..2047 a throttle.
    """
    if isinstance(pwm, bool) or not isinstance(pwm, int):
        raise TypeError(f"pwm must be an int width in us, got {pwm!r}")
    if pwm < 0 or pwm > 65535:
        raise ValueError(f"pwm must be a 16-bit width in us (0..65535), got {pwm}")
    return pwm_rule.dshot_value(pwm, reversible=reversible) if armed else 0


@dataclass(frozen=True)
class EscSetup:
    """How the ESCs read their DShot values.

    ``deadband``: DShot steps at the bottom of each 3D band that the ESC reads as a stop (0:
    none; a normal-mode output is not affected). ``reversal_delay`` [s]: how long a 3D ESC
    holds a stop after being asked to change direction before it spins the other way.
    """

    dshot: DShot
    deadband: int = 0
    reversal_delay: float = 0.0

    def __post_init__(self) -> None:
        if not 0 <= self.deadband < dshot.BAND_SPAN:
            raise ValueError(f"ESC deadband must be 0..{dshot.BAND_SPAN - 1} DShot steps, "
                             f"got {self.deadband}")
        if not (math.isfinite(self.reversal_delay) and 0.0 <= self.reversal_delay <= 10.0):
            raise ValueError(f"ESC reversal_delay must be 0..10 s, got {self.reversal_delay}")


def speed_command(setup: EscSetup, value: int, *, reversible: bool) -> float:
    """Signed rotor speed [rad/s] an ESC runs at for DShot ``value`` (> 0 forward).

    A normal-mode ESC reads 48..2047 as forward throttle (Eq. 2); a 3D ESC reads the two
    bands, minus its dead band, as the two spin directions. Values below 48 (stop and
    DShot commands) give 0.
    """
    if not 0 <= value <= dshot.DSHOT_MAX:
        raise ValueError(f"DShot value must be 0..{dshot.DSHOT_MAX}, got {value}")
    if value < dshot.DSHOT_MIN:
        return 0.0
    if not reversible:
        return float(dshot.speed_from_dshot(setup.dshot, value))
    lo = dshot.BAND_HIGH[0] if value >= dshot.BAND_HIGH[0] else dshot.BAND_LOW[0]
    if value - lo < setup.deadband:
        return 0.0
    u, rev = dshot.from_3d(setup.dshot, value)
    w = float(dshot.speed_from_dshot(setup.dshot, float(u)))
    return -w if bool(rev) else w


class Esc:
    """One ESC: DShot value in, the speed command the rotor follows out, with the reversal.

    The rotor's own lag is the plant's (``vehicle.rotor.time_constant``); this adds only what
    the ESC decides: a direction change passes through a stop held ``reversal_delay``.
    """

    def __init__(self, setup: EscSetup, *, reversible: bool) -> None:
        self.setup = setup
        self.reversible = reversible
        self.direction = 0
        """+1 / -1 the direction the ESC last drove, 0 before any."""
        self._stopped_at: float | None = None
        self._speeds: dict[int, float] = {}   # speed_command per DShot value (a pure map)

    def step(self, t: float, value: int) -> float:
        """The signed speed command [rad/s] at time ``t`` [s] for DShot ``value``.

        A reversal waits until ``reversal_delay`` after the ESC stopped driving the old
        direction (a stop commanded earlier counts)."""
        if not math.isfinite(t):
            raise ValueError(f"ESC time must be finite, got {t!r}")
        w = self._speeds.get(value)
        if w is None:
            w = self._speeds[value] = speed_command(self.setup, value,
                                                    reversible=self.reversible)
        if w == 0.0:
            if self._stopped_at is None:
                self._stopped_at = t
            return 0.0
        want = 1 if w > 0.0 else -1
        if self.direction in (0, want):
            self.direction = want
            self._stopped_at = None
            return w
        if self._stopped_at is None:
            self._stopped_at = t
        if t + 1e-12 < self._stopped_at + self.setup.reversal_delay:
            return 0.0
        self.direction = want
        self._stopped_at = None
        return w
