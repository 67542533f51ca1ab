"""ArduPilot's output rule: the pulse width [us] its mixer or a script sets on an output, and
the DShot value its HAL sends for it (``libraries/AP_HAL_ChibiOS/RCOutput.cpp``). The one
PWM <-> DShot codec of rqd: the rotor driver, the fake flight controller, the ESC model of
SITL runs and the rotor calibration all use it.

* The width is clamped to 1000..2000 us and becomes ``v = min(2 (pwm - 1000), 1999)``.
* On a reversible output (a bit of ``SERVO_BLH_3DMASK``, DShot 3D) 1500 us is the stop:
  ``v < 1000`` becomes ``1999 - v``, ``v > 1000`` becomes ``v - 1000``, ``v = 1000`` is 0.
* A non-zero value is offset by ``DSHOT_ZERO_THROTTLE`` (48, ``AP_HAL/RCOutput.h``) into
  DShot's throttle range 48..2047; 0 is a stop, and so is a width of 0 (no pulse).

So on a 3D output 1501..2000 us is the low band (DShot 50..1047) and 1499..1000 us the high
band (1049..2047), each from slow to fast; on a normal output 1001..2000 us is 50..2047.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from rqd.controllers.dshot import BAND_HIGH, BAND_LOW, DSHOT_MAX, DSHOT_MIN

I64 = NDArray[np.int64]

PWM_MIN = 1000
"""[us] the HAL clamps a width to PWM_MIN..PWM_MAX; a normal output at or below it stops."""
PWM_MAX = 2000
PWM_3D_STOP = 1500
"""[us] the stop of a reversible (3D) output."""
PWM_SPAN = 500
"""[us] from the 3D stop to full speed in either direction: the actuator's steps."""
DSHOT_ZERO_THROTTLE = DSHOT_MIN
"""ArduPilot's offset from its 0..1999 scale into DShot's throttle range (48..2047)."""


def dshot_value(pwm: int, *, reversible: bool) -> int:
    """The DShot value sent for one output width ``pwm`` [us] (the scalar form of
    :func:`dshot_from_pwm`, for per-frame loops)."""
    if pwm == 0:
        return 0
    v = min(2 * (min(max(pwm, PWM_MIN), PWM_MAX) - PWM_MIN), 1999)
    if reversible:
        v = 1999 - v if v < 1000 else (v - 1000 if v > 1000 else 0)
    return v + DSHOT_ZERO_THROTTLE if v != 0 else 0


def dshot_from_pwm(pwm: ArrayLike, reversible: ArrayLike = False) -> I64:
    """The DShot values sent for output widths ``pwm`` [us]; ``reversible`` per output."""
    p = np.asarray(pwm, dtype=np.int64)
    rev = np.broadcast_to(np.asarray(reversible, dtype=bool), p.shape)
    v = np.minimum(2 * (np.clip(p, PWM_MIN, PWM_MAX) - PWM_MIN), 1999)
    v = np.where(rev, np.where(v < 1000, 1999 - v, np.where(v > 1000, v - 1000, 0)), v)
    out: I64 = np.where((p == 0) | (v == 0), 0, v + DSHOT_ZERO_THROTTLE).astype(np.int64)
    return out


def dshot3d_from_pwm(pwm: ArrayLike) -> I64:
    """The DShot 3D values sent for widths ``pwm`` [us] on ``SERVO_BLH_3DMASK`` outputs."""
    return dshot_from_pwm(pwm, True)


def pwm_from_dshot(value: ArrayLike, reversible: ArrayLike = False) -> I64:
    """The width [us] whose DShot value (:func:`dshot_from_pwm`) is nearest ``value``, inside
    the band ``value`` is in (one PWM step is two DShot steps); the stop for values below 48."""
    d = np.asarray(value, dtype=np.int64)
    rev = np.broadcast_to(np.asarray(reversible, dtype=bool), d.shape)
    z = DSHOT_ZERO_THROTTLE
    dn = np.clip(d, z, DSHOT_MAX)
    normal = np.where(d < z, PWM_MIN, np.maximum(PWM_MIN + (dn - z + 1) // 2, PWM_MIN + 1))
    # low band v = 2 (pwm - 1000) - 1000 + 48 above 1500; high band v = 2047 - 2 (pwm - 1000)
    low = np.clip((np.clip(d, BAND_LOW[0], BAND_LOW[1]) + 1000 - z + 1) // 2 + PWM_MIN,
                  PWM_3D_STOP + 1, PWM_MAX)
    high = np.clip(PWM_MIN + (DSHOT_MAX - np.clip(d, BAND_HIGH[0], BAND_HIGH[1]) + 1) // 2,
                   PWM_MIN, PWM_3D_STOP - 1)
    three_d = np.where(d >= BAND_HIGH[0], high, np.where(d >= z, low, PWM_3D_STOP))
    out: I64 = np.where(rev, three_d, normal).astype(np.int64)
    return out
