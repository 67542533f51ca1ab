"""The simulated Roller-Quadrotor: flying, pivoting (transition) and rolling on one rigid body.

Frames and conventions (controllers/mixer.py): body FLU, world ENU, rotors 1 (+a, +a),
2 (+a, -a), 3 (-a, -a), 4 (-a, +a); the centre of mass sits at the wheel centre (body
origin). The wheel is a thin disc of radius R_w in the body x-y plane, so lying flat the
centre of mass is at floor height (z = 0) and the rim touches the floor at a point. Wheel
rate w_w > 0 rolls the vehicle forward (the wheel turns about body -z relative to the frame);
servo speed = i w_w. Units SI throughout.

One contact model, three sets of coordinates of the same rigid body:

* **airborne**: the full 6-DOF body (position, velocity, quaternion, body rates) under Eq. 5:
  thrust along body z, gravity, linear drag, X-frame moments, rotor drag torques, and the
  gyroscopic term w x I w. Touching the floor with the rim lands on the rim point (edge pivot)
  or, when nearly level, flat; touching a box is a collision.
* **flat**: lying on the wheel face (face up or upside down). The floor carries
  N = m g - (vertical thrust); N < 0 is a take-off (``lift_off``). When the thrust moment about
  the best rim point beats the weight's moment about it, the body starts to pivot there.
  Sliding and turning on the floor meet Coulomb friction.
* **rim** (reported as ``pivot`` or ``upright``): the body stands on one rim point with the
  wheel axle tilted; theta is the angle between the wheel plane and the floor (0 flat,
  pi/2 upright, pi flat on the far face). The tilt follows the inverted pendulum about the
  contact line, Eq. 6 with the body's own inertia (I_p = I_xx + m R_w^2) and every rotor's
  thrust moment. The contact point rolls without slip along the wheel's tangent: effective
  mass m + I_wheel / R_w^2 under the servo torque (through the gear model of
  controllers/wheel.py), rolling resistance C_rr N, aerodynamic drag and, while upright,
  horn-gimbal drag. Yaw about the vertical through the contact from the rotors' couple
  (Eq. 9) and drag torques against a turning resistance (Coulomb, scaled with N, plus
  viscous). The normal and friction forces come out of the same equations; N <= 0 is a
  lift-off, a friction demand outside the cone starts a slide (the contact then moves under
  kinetic friction, in both the rolling and the lateral direction, until the slip stops).
  Upright, the horn gimbals hold theta at pi/2 with a stiff support whose moment is limited
  to the weight's moment about the footprint edge (m g w/2); when the tipping moment (thrust,
  centrifugal, gyroscopic) wins, theta leaves the footprint (atan(w/2 / R_w)) and the
  vehicle tips over (controllers.pendulum.Support: the same model the transition controller
  uses; a deliberate lie-down leaves the footprint the same way and reports ``tip_over``
  "back to the face"). Arriving at upright too fast overshoots and tips over the far side.
  Reaching theta = 0 or pi again lands flat.

Integration: fixed step (``rate`` Hz, >= 1 kHz); positions by velocity Verlet with the
force held over the step (exact in free fall), body rates by Heun (second order, keeps the
rotational energy of a tumbling body), reduced coordinates by semi-implicit Euler. The inner
step is plain float arithmetic for speed. Randomness (the optional rolling disturbance,
``vehicle.contact.disturbance_force``) comes from a seeded numpy Generator: the same seed
gives the same trajectory bit for bit.

The rotor, wheel and geometry constants are read off the controllers' models
(controllers.rotor Eq. 1, controllers.wheel Eq. 3, controllers.mixer geometry) once, at
construction, from the *true* vehicle: the nominal one plus ``[fakes.truth]``
(:class:`rqd.config.truth.Truth`), which the controllers never see. With no truth the centre
of mass sits at the wheel centre, so the pivot lever is R_w and the thrust lever for rotors
1, 4 is R_w + a; geometry.pivot_to_cg and geometry.pivot_to_thrust are the controllers'
estimates of those. The truth's deviations:

* each rotor its own k_f, k_f,rev, k_m and time constant; rotors reach DShot's top speed
  (Eq. 2), so the thrust limit is k_f there (one truth for thrust);
* an ESC reversal delay (a reversing rotor stops at zero and stays stopped that long) and a
  dead band (commands below it stop the rotor);
* a centre of gravity off the wheel centre: in the wheel plane it changes each pivot's
  H_g (and the upright support's window) and the rotors' arms in flight; along the axle it
  turns the pendulum's CG angle by atan(e / H_g) (a standing tipping moment m g e). Lying
  flat the CG is reported at floor height, and an offset along the rim's tangent is not
  modelled (the wheel would roll to bring it over the contact);
* a servo torque constant unlike the nominal the servo converts its current with, servo
  friction (Coulomb, at the wheel), wheel slip (ground speed (1 - s) w_w R_w);
* floor compliance (``floor_compliance``): the rim sinks d = N / k (contact.stiffness) and
  the floor's damping (contact.damping) over the patch of half-length sqrt(2 R_w d) resists
  the pivot, c a^2 / 3 per rad/s;
* floor irregularity as a random torque about the pivot line and about the vertical,
  ``floor_torque`` 1-sigma held for contact.disturbance_period, besides the force.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from enum import StrEnum
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike

from rqd.config import Config
from rqd.config.truth import Truth, true_vehicle
from rqd.config.vehicle import Vehicle
from rqd.controllers import mixer, pendulum, rotor, wheel
from rqd.controllers.frames import qmul, quat_about_x, quat_about_z, rotation_matrix
from rqd.drivers.fake.battery import Battery, PowerModel
from rqd.drivers.fake.ports import F64, PlantPort
from rqd.drivers.fake.world import Collider, Hit, World

_AIR, _FLAT, _RIM = 0, 1, 2
_HALF_PI = math.pi / 2.0
_EVENT_CAP = 10000


class Mode(StrEnum):
    """How the vehicle touches the floor."""

    AIRBORNE = "airborne"
    FLAT = "flat"
    PIVOT = "pivot"
    UPRIGHT = "upright"


class EventKind(StrEnum):
    """What happened at a contact."""

    LIFT_OFF = "lift_off"
    """The floor stopped carrying the vehicle (normal force <= 0)."""
    TOUCH_DOWN = "touch_down"
    """The vehicle came down on the floor (from the air, or from a pivot onto its face)."""
    SLIDE = "slide"
    """The friction cone was violated: the contact slides."""
    STICK = "stick"
    """A sliding contact stopped slipping."""
    TIP_OVER = "tip_over"
    """The tipping moment beat the upright support: the vehicle falls off upright."""
    COLLISION = "collision"
    """The vehicle touched a box of the world."""


@dataclass(frozen=True)
class ContactEvent:
    """One contact event: kind, plant time [s], world point [m], and a short detail."""

    kind: EventKind
    t: float
    point: tuple[float, float, float]
    mode: Mode
    """Contact mode after the event."""
    detail: str = ""
    rate: float | None = None
    """|theta'| [rad/s] when a rim touchdown lands on a face (None for other events)."""


@dataclass(frozen=True)
class ContactReport:
    """The contact state now, and the events since the last ``drain_events``."""

    mode: Mode
    normal_force: float
    """Floor normal force [N] (0 airborne)."""
    friction_force: float
    """Magnitude of the floor friction force at the contact [N]."""
    sliding: bool
    point: tuple[float, float, float] | None
    """Rim contact point on the floor [m] (pivot/upright), CG foot point (flat), else None."""
    events: tuple[ContactEvent, ...] = field(default=())


def _coulomb(v: float, stop: float) -> float:
    """Apply a Coulomb friction velocity decrement ``stop`` >= 0 against ``v``; sticks at 0."""
    if v > stop:
        return v - stop
    if v < -stop:
        return v + stop
    return 0.0


class Plant:
    """The simulated vehicle (implements :class:`rqd.drivers.fake.ports.PlantPort`).

    ``vehicle`` is the nominal vehicle (the controllers' model) and ``truth`` how this one
    differs from it (:class:`rqd.config.truth.Truth`, default none): the plant simulates
    :func:`rqd.config.truth.true_vehicle` (``self.vehicle``) with each rotor's own
    coefficients, the CG offset, the ESC's reversal, wheel slip, floor compliance and floor
    irregularity of ``truth``. ``rate`` [Hz] is the fixed integration rate (>= 1000);
    ``world`` adds boxes to the floor; ``seed`` seeds the disturbance generator; ``soc`` is
    the battery's initial state of charge. The vehicle starts lying flat at the origin,
    yaw 0; use the ``place_*`` methods for other starts.
    """

    def __init__(self, vehicle: Vehicle, *, rate: float = 1000.0, world: World | None = None,
                 seed: int = 0, soc: float = 1.0, truth: Truth | None = None) -> None:
        if not (math.isfinite(rate) and rate >= 1000.0):
            raise ValueError(f"plant rate must be >= 1000 Hz (got {rate!r})")
        self.nominal = vehicle
        """The vehicle the controllers believe in."""
        self.truth = truth if truth is not None else Truth()
        vehicle = true_vehicle(vehicle, self.truth)
        self.vehicle = vehicle
        """The vehicle simulated: nominal plus the truth's deviations."""
        self.world = world if world is not None else World()
        self.rate = rate
        self.h = 1.0 / rate
        self._rng = np.random.default_rng(seed)
        self.battery = Battery(vehicle.battery, soc=soc)
        self._power = PowerModel.from_vehicle(vehicle)
        v, rc, wc, cc = vehicle, vehicle.rotor, vehicle.wheel, vehicle.contact
        tr = self.truth
        # -- constants read off the controllers' models, each rotor its own ------------------
        nr = self.nominal.rotor
        kf_kr = rotor.thrust(nr, [1.0, -1.0])
        km = float(rotor.drag_torque(nr, 1.0))
        self._kf4 = tuple(float(kf_kr[0]) * (1.0 + d) for d in tr.k_f_rel)
        self._kr4 = tuple(float(-kf_kr[1]) * (1.0 + d) for d in tr.k_f_rev_rel)
        self._km4 = tuple(km * (1.0 + d) for d in tr.k_m_rel)
        pos = mixer.rotor_positions(v)
        self._xs = tuple(float(p[0]) for p in pos)
        self._ys = tuple(float(p[1]) for p in pos)
        self._spin = tuple(float(s) for s in rc.spin)
        self._skm = tuple(sp * k for sp, k in zip(self._spin, self._km4, strict=True))
        # one truth for thrust: the rotors reach DShot's top speed (Eq. 2) either way
        self._w_fwd_max = self._w_rev_max = v.dshot.top_speed
        self._alpha4 = tuple(1.0 - math.exp(-self.h / (nr.time_constant * (1.0 + d)))
                             for d in tr.time_constant_rel)
        self._esc_delay, self._esc_band = tr.esc_reversal_delay, tr.esc_dead_band
        self._esc = self._esc_delay > 0.0 or self._esc_band > 0.0
        self._esc_hold = [0.0, 0.0, 0.0, 0.0]
        self._gear = wheel.wheel_torque(wc, 1.0)         # wheel torque per servo torque
        self._ratio = wheel.servo_speed(wc, 1.0)         # servo speed per wheel speed
        self._tau_s_max = wheel.servo_torque_limit(wc)
        # the servo is told a torque through the nominal torque constant; it makes the true
        self._kt_scale = wc.torque_constant / self.nominal.wheel.torque_constant
        self._ws_max = wc.servo_speed_max
        self._meff = wheel.effective_mass(v)
        self._R = v.geometry.wheel_radius
        self._Rr = self._R * (1.0 - tr.wheel_slip)
        """Rolling radius [m]: ground speed per wheel rate, less than R_w by the slip."""
        self._hw = v.geometry.width_rolling / 2.0
        # centre of gravity off the wheel centre (body frame) and the rotors' arms about it
        self._cgx, self._cgy = tr.cg_across_axis
        self._cgz = tr.cg_along_axis
        self._xa = tuple(x - self._cgx for x in self._xs)
        self._ya = tuple(y - self._cgy for y in self._ys)
        self._L, self._dl, self._cg_yc = self._R, 0.0, 0.0
        # floor compliance: viscous pivot resistance over the contact patch
        self._fc_on = tr.floor_compliance
        self._fc_k, self._fc_c = cc.stiffness, cc.damping
        self._m = v.mass
        self._g = v.gravity
        self._W = v.weight
        self._ixx, self._iyy, self._izz = v.inertia.ixx, v.inertia.iyy, v.inertia.izz
        self._iyaw = v.inertia.yaw_rolling
        self._iw = v.inertia.wheel_spin
        self._cd = rc.drag_coefficient
        self._mu = cc.friction
        self._crr = wc.rolling_resistance
        self._cg = wc.gimbal_drag
        self._ttr = wc.turning_resistance
        self._tdamp = wc.turning_damping
        self._tbear = wc.wheel_bearing_friction
        # the horn gimbals' upright support: controllers.pendulum.Support (one model for the
        # plant and the transition controller), with the plant's CG height R_w
        self._sup = pendulum.Support.of(v, cg_height=self._R)
        self._sup_torque = self._sup.torque          # bound once: the step calls them
        self._sup_after = self._sup.engaged_after
        self._stick = cc.stick_speed
        self._flat_sin = math.sin(cc.flat_touchdown_angle)
        self._rest = cc.restitution
        self._dist_sigma = cc.disturbance_force
        self._dist_torque = tr.floor_torque
        self._dist_on = self._dist_sigma > 0.0 or self._dist_torque > 0.0
        self._dist_every = max(1, round(cc.disturbance_period * rate))
        self._collider = Collider(self.world, self._R, self._hw)
        # -- state ----------------------------------------------------------------------------
        self._n = 0
        self._t_req = 0.0
        self._mode = _FLAT
        self._w = [0.0, 0.0, 0.0, 0.0]
        self._c = [0.0, 0.0, 0.0, 0.0]
        self._tau_cmd = 0.0
        self._tau_s = 0.0
        self._phi = 0.0
        self._ww = 0.0
        # airborne
        self._p = [0.0, 0.0, 0.0]
        self._v = [0.0, 0.0, 0.0]
        self._q = (1.0, 0.0, 0.0, 0.0)
        self._om = [0.0, 0.0, 0.0]
        # flat
        self._face = 1.0
        self._psi = 0.0
        self._r = 0.0
        # rim
        self._cx = self._cy = 0.0
        self._th = self._thd = 0.0
        self._vf = 0.0
        self._sd = 0.0
        self._beta = 0.0
        self._xc: tuple[float, ...] = self._xs
        self._yc: tuple[float, ...] = self._ys
        self._ixc = self._ixx
        self._izc = self._izz
        self._engaged = False
        self._sliding = False
        self._slip_dir = (0.0, 1.0)
        self._crossed = False
        # diagnostics
        self._normal = self._W
        self._td_rate: float | None = None
        self._friction = 0.0
        self._events: list[ContactEvent] = []
        self._touching: set[int] = set()
        self._dist = (0.0, 0.0)
        self._dist_t = (0.0, 0.0)
        self._dist_buf: list[float] = []
        self._dist_tbuf: list[float] = []
        self._e_n = 0
        self._cache_n = -1
        self._cache: tuple[float, ...] = ()
        self._bat_every = max(1, round(rate / 200.0))

    # -- placement -----------------------------------------------------------------------------
    def place_flat(self, x: float = 0.0, y: float = 0.0, yaw: float = 0.0,
                   upside_down: bool = False) -> None:
        """Put the vehicle at rest lying flat at (x, y) [m] with yaw [rad]."""
        self._mode = _FLAT
        self._p = [x, y, 0.0]
        self._v = [0.0, 0.0, 0.0]
        self._psi, self._r = yaw, 0.0
        self._face = -1.0 if upside_down else 1.0
        self._sliding = False
        self._cache_n = -1

    def place_upright(self, x: float = 0.0, y: float = 0.0, heading: float = 0.0,
                      wheel_rate: float = 0.0, yaw_rate: float = 0.0) -> None:
        """Stand the vehicle upright on its rim at (x, y) [m], rolling along ``heading``
        [rad] at ``wheel_rate`` [rad/s] (v = w_w R_w), turning at ``yaw_rate`` [rad/s]."""
        self._enter_rim(0.0, x, y, heading, _HALF_PI, 0.0, wheel_rate * self._Rr, yaw_rate,
                        0.0)
        self._ww = wheel_rate
        self._engaged = True

    def place_airborne(self, position: tuple[float, float, float],
                       velocity: tuple[float, float, float] = (0.0, 0.0, 0.0),
                       attitude: tuple[float, float, float, float] = (1.0, 0.0, 0.0, 0.0),
                       body_rates: tuple[float, float, float] = (0.0, 0.0, 0.0)) -> None:
        """Put the vehicle in the air: position [m], velocity [m/s], quaternion [w,x,y,z]
        body to world, body rates [rad/s]."""
        n = math.sqrt(sum(c * c for c in attitude))
        if not n > 0:
            raise ValueError("attitude quaternion must be non-zero")
        self._mode = _AIR
        self._p = [float(c) for c in position]
        self._v = [float(c) for c in velocity]
        self._q = (attitude[0] / n, attitude[1] / n, attitude[2] / n, attitude[3] / n)
        self._om = [float(c) for c in body_rates]
        self._sliding = False
        self._cache_n = -1

    def set_rotor_speeds(self, omega: ArrayLike) -> None:
        """Set the actual and the commanded rotor speeds at once [rad/s] (test setup)."""
        self.set_rotor_commands(np.asarray(omega, dtype=float))
        self._w = list(self._c)

    @property
    def collider(self) -> Collider:
        """The world's collider (its boxes can be moved: other vehicles in a fleet run)."""
        return self._collider

    # -- PlantPort -------------------------------------------------------------------------------
    @property
    def t(self) -> float:
        """Plant time [s]."""
        return self._n * self.h

    def set_rotor_commands(self, omega: F64) -> None:
        """Commanded signed rotor speeds [rad/s], clipped to what the rotors can reach."""
        if type(omega) is np.ndarray and omega.dtype == np.float64 and omega.shape == (4,):
            vals = omega.tolist()  # the flight controller's case, at its loop rate
        else:
            a = np.asarray(omega, dtype=float).reshape(-1)
            if a.shape != (4,):
                raise ValueError(f"rotor commands: expected 4 speeds, got shape {a.shape}")
            vals = a.tolist()
        if not all(map(math.isfinite, vals)):
            raise ValueError("rotor commands must be finite")
        fm, rm = self._w_fwd_max, self._w_rev_max
        self._c = [min(fm, max(-rm, x)) for x in vals]

    def rotor_speeds(self) -> F64:
        """Actual signed rotor speeds [rad/s] after the motor lag."""
        return np.array(self._w)

    def thrusts(self) -> F64:
        """Signed rotor thrusts [N] (Eq. 1)."""
        return np.array([kf * w * w if w >= 0 else -kr * w * w
                         for w, kf, kr in zip(self._w, self._kf4, self._kr4, strict=True)])

    def set_servo_torque(self, tau: float) -> None:
        """Servo output torque before the gears [N m]; the current limit applies."""
        if not math.isfinite(tau):
            raise ValueError("servo torque must be finite")
        self._tau_cmd = float(tau)

    def servo_torque(self) -> float:
        """Servo torque actually applied after the current and speed limits [N m]."""
        return self._tau_s

    def servo_current(self) -> float:
        """Servo phase current for the applied torque [A]."""
        return self._tau_s / self.vehicle.wheel.torque_constant

    def servo_speed(self) -> float:
        """Servo output shaft speed relative to the frame [rad/s] (wheel speed times i)."""
        return self._ww * self._ratio

    def servo_angle(self) -> float:
        """Servo output shaft angle [rad], unwrapped."""
        return self._phi * self._ratio

    def full_state(self) -> tuple[float, ...]:
        """(p [m], v [m/s], q [w, x, y, z], body rates [rad/s]) as 13 floats: what
        :meth:`position`, :meth:`velocity`, :meth:`attitude` and :meth:`body_rates` return,
        in one call and without arrays (the fake flight controller reads it every loop)."""
        return self._full()

    def position(self) -> F64:
        """Centre of mass in the world, ENU [m]."""
        return np.array(self._full()[0:3])

    def velocity(self) -> F64:
        """World velocity of the centre of mass, ENU [m/s]."""
        return np.array(self._full()[3:6])

    def attitude(self) -> F64:
        """Quaternion [w, x, y, z] body FLU to world ENU."""
        return np.array(self._full()[6:10])

    def body_rates(self) -> F64:
        """Angular velocity of the frame in body FLU [rad/s]."""
        return np.array(self._full()[10:13])

    def battery_voltage(self) -> float:
        """Terminal voltage [V]."""
        return self.battery.voltage

    def battery_current(self) -> float:
        """Pack current [A]."""
        return self.battery.current

    def consumed_mah(self) -> float:
        """Charge drawn since start [mAh]."""
        return self.battery.consumed_mah

    def drain_battery(self, mah: float) -> None:
        """Fault hook: take charge out of the pack [mAh]."""
        self.battery.drain(mah)

    def electrical_power(self) -> float:
        """Electrical power the vehicle draws now [W]."""
        return self._power.total(tuple(self.thrusts()), tuple(self._w), self._tau_s,
                                 self.servo_speed())

    def on_ground(self) -> bool:
        """True while any part touches the floor."""
        return self._mode != _AIR

    # -- convenience getters --------------------------------------------------------------------
    @property
    def mode(self) -> Mode:
        """Contact mode now."""
        if self._mode == _AIR:
            return Mode.AIRBORNE
        if self._mode == _FLAT:
            return Mode.FLAT
        return Mode.UPRIGHT if self._engaged else Mode.PIVOT

    @property
    def contact(self) -> ContactReport:
        """Contact state and the events since the last :meth:`drain_events`."""
        point: tuple[float, float, float] | None = None
        if self._mode == _RIM:
            point = (self._cx, self._cy, 0.0)
        elif self._mode == _FLAT:
            point = (self._p[0], self._p[1], 0.0)
        normal = 0.0 if self._mode == _AIR else self._normal
        fric = 0.0 if self._mode == _AIR else self._friction
        return ContactReport(self.mode, normal, fric, self._sliding, point,
                             tuple(self._events))

    @property
    def events(self) -> tuple[ContactEvent, ...]:
        """Contact events not yet drained."""
        return tuple(self._events)

    def drain_events(self) -> list[ContactEvent]:
        """Return and forget the contact events so far."""
        out, self._events = self._events, []
        return out

    def theta(self) -> float:
        """Transition angle between wheel plane and floor [rad]: 0 flat, pi/2 upright."""
        if self._mode == _RIM:
            return self._th
        if self._mode == _FLAT:
            return 0.0 if self._face > 0 else math.pi
        r = rotation_matrix(self._q)
        return math.acos(max(-1.0, min(1.0, r[2][2])))

    @property
    def touchdown_rate(self) -> float | None:
        """|theta'| [rad/s] at the last touchdown from the rim onto a face (lying down, or
        tipping over), None before any."""
        return self._td_rate

    def theta_rate(self) -> float:
        """Rate of the transition angle [rad/s]."""
        if self._mode == _RIM:
            return self._thd
        if self._mode == _FLAT:
            return 0.0
        r = rotation_matrix(self._q)
        ax, ay = -r[1][2], r[0][2]
        s = math.hypot(ax, ay)
        if s < 1e-9:
            return 0.0
        o = self._om
        wx = r[0][0] * o[0] + r[0][1] * o[1] + r[0][2] * o[2]
        wy = r[1][0] * o[0] + r[1][1] * o[1] + r[1][2] * o[2]
        return (wx * ax + wy * ay) / s

    def yaw(self) -> float:
        """Heading [rad]: of the rolling direction on the rim, of body x otherwise."""
        if self._mode == _RIM:
            return self._psi
        if self._mode == _FLAT:
            return self._psi
        r = rotation_matrix(self._q)
        return math.atan2(r[1][0], r[0][0])

    def yaw_rate(self) -> float:
        """Rate of turn about the world vertical [rad/s]."""
        if self._mode != _AIR:
            return self._r
        r = rotation_matrix(self._q)
        o = self._om
        return r[2][0] * o[0] + r[2][1] * o[1] + r[2][2] * o[2]

    def ground_speed(self) -> float:
        """Signed speed along the heading [m/s] (rolling: of the contact point)."""
        if self._mode == _RIM:
            return self._vf
        ps = self.yaw()
        vx, vy = self._full()[3:5]
        return vx * math.cos(ps) + vy * math.sin(ps)

    def wheel_rate(self) -> float:
        """Wheel speed relative to the frame [rad/s], > 0 rolls forward."""
        return self._ww

    def wheel_angle(self) -> float:
        """Wheel angle relative to the frame [rad], unwrapped."""
        return self._phi

    # -- stepping -----------------------------------------------------------------------------------
    def step(self, dt: float) -> None:
        """Advance the physics by dt [s] in fixed steps (a remainder carries over)."""
        if not (math.isfinite(dt) and dt >= 0.0):
            raise ValueError(f"step: dt must be finite and >= 0 (got {dt!r})")
        self._t_req += dt
        h = self.h
        n_target = math.floor(self._t_req / h + 1e-6)
        while self._n < n_target:
            self._step()

    def run_steps(self, n: int) -> None:
        """Advance exactly ``n`` fixed steps."""
        for _ in range(n):
            self._step()
        self._t_req = max(self._t_req, self._n * self.h)

    def _esc_targets(self, h: float) -> list[float]:
        """The speeds the ESCs drive toward: a command inside the dead band stops the rotor;
        a rotor held stopped after a reversal stays stopped (:meth:`_esc_after`)."""
        band, w, out = self._esc_band, self._w, list(self._c)
        hold = self._esc_hold
        for i in range(4):
            if -band < out[i] < band:
                out[i] = 0.0
            if hold[i] > 0.0:
                hold[i] -= h
                w[i] = out[i] = 0.0
        return out

    def _esc_after(self, before: tuple[float, float, float, float]) -> None:
        """After the lag step: a rotor that reached zero while reversing stops there for the
        reversal delay; one spinning down inside the dead band stops."""
        band, w = self._esc_band, self._w
        for i in range(4):
            b, a = before[i], w[i]
            if (b > 0.0 > a) or (b < 0.0 < a):
                w[i] = 0.0
                self._esc_hold[i] = self._esc_delay
            elif -band < a < band and abs(a) < abs(b):
                w[i] = 0.0

    def _step(self) -> None:
        h = self.h
        # rotors: first-order lag (each its own time constant), Eq. 1 with each its own k_f
        a0, a1, a2, a3 = self._alpha4
        w = self._w
        if self._esc:
            c = self._esc_targets(h)
            before = (w[0], w[1], w[2], w[3])
        else:
            c = self._c
        w0 = w[0] + (c[0] - w[0]) * a0
        w1 = w[1] + (c[1] - w[1]) * a1
        w2 = w[2] + (c[2] - w[2]) * a2
        w3 = w[3] + (c[3] - w[3]) * a3
        w[0], w[1], w[2], w[3] = w0, w1, w2, w3
        if self._esc:
            self._esc_after(before)
            w0, w1, w2, w3 = w
        kf, kr = self._kf4, self._kr4
        f0 = kf[0] * w0 * w0 if w0 >= 0 else -kr[0] * w0 * w0
        f1 = kf[1] * w1 * w1 if w1 >= 0 else -kr[1] * w1 * w1
        f2 = kf[2] * w2 * w2 if w2 >= 0 else -kr[2] * w2 * w2
        f3 = kf[3] * w3 * w3 if w3 >= 0 else -kr[3] * w3 * w3
        sk = self._skm
        qz = -(sk[0] * w0 * abs(w0) + sk[1] * w1 * abs(w1) + sk[2] * w2 * abs(w2)
               + sk[3] * w3 * abs(w3))
        # servo: current limit, speed limit, gears (Eq. 3)
        ts = self._tau_cmd * self._kt_scale
        tmax = self._tau_s_max
        if ts > tmax:
            ts = tmax
        elif ts < -tmax:
            ts = -tmax
        wsv = self._ww * self._ratio
        if abs(wsv) >= self._ws_max and ts * wsv > 0:
            ts = 0.0
        self._tau_s = ts
        tw = self._gear * ts
        # disturbance (rolling only)
        if self._dist_on and self._n % self._dist_every == 0:
            if self._dist_sigma > 0.0:
                if not self._dist_buf:
                    self._dist_buf = [float(x) for x in
                                      self._rng.standard_normal(512) * self._dist_sigma]
                self._dist = (self._dist_buf.pop(), self._dist_buf.pop())
            if self._dist_torque > 0.0:
                if not self._dist_tbuf:
                    self._dist_tbuf = [float(x) for x in
                                       self._rng.standard_normal(512) * self._dist_torque]
                self._dist_t = (self._dist_tbuf.pop(), self._dist_tbuf.pop())
        mode = self._mode
        if mode == _AIR:
            self._step_air(h, f0, f1, f2, f3, qz, tw)
        elif mode == _FLAT:
            self._step_flat(h, f0, f1, f2, f3, qz, tw)
        else:
            self._step_rim(h, f0, f1, f2, f3, qz, tw)
        # electrical power, sampled every few steps (it changes with the motor lag, 30 ms)
        self._e_n += 1
        if self._e_n >= self._bat_every:
            pm = self._power
            p = pm.base_w
            if ts != 0.0:
                p += pm.servo_power(ts, wsv)
            for f, ww in ((f0, w0), (f1, w1), (f2, w2), (f3, w3)):
                p += pm.rotor_power(f, ww)  # the one power model (drivers/fake/battery.py)
            self.battery.draw(p, self._e_n * h)
            self._e_n = 0
        self._n += 1

    # -- airborne -------------------------------------------------------------------------------------
    def _step_air(self, h: float, f0: float, f1: float, f2: float, f3: float, qz: float,
                  tw: float) -> None:
        qw, qx, qy, qzz = self._q
        r02 = 2.0 * (qx * qzz + qw * qy)
        r12 = 2.0 * (qy * qzz - qw * qx)
        r22 = 1.0 - 2.0 * (qx * qx + qy * qy)
        u = f0 + f1 + f2 + f3
        m = self._m
        cd = self._cd
        p, v = self._p, self._v
        ax = (u * r02 - cd * v[0]) / m
        ay = (u * r12 - cd * v[1]) / m
        az = (u * r22 - cd * v[2]) / m - self._g
        hh = 0.5 * h * h
        p[0] += v[0] * h + ax * hh
        p[1] += v[1] * h + ay * hh
        p[2] += v[2] * h + az * hh
        v[0] += ax * h
        v[1] += ay * h
        v[2] += az * h
        # moments (body, about the CG) and Heun for the rates with the gyroscopic term
        xs, ys = self._xa, self._ya
        tx = f0 * ys[0] + f1 * ys[1] + f2 * ys[2] + f3 * ys[3]
        ty = -(f0 * xs[0] + f1 * xs[1] + f2 * xs[2] + f3 * xs[3])
        tz = qz + tw  # reaction of the wheel drive on the frame
        ix, iy, iz = self._ixx, self._iyy, self._izz
        o = self._om
        wx, wy, wz = o[0], o[1], o[2]
        k1x = (tx - (iz - iy) * wy * wz) / ix
        k1y = (ty - (ix - iz) * wz * wx) / iy
        k1z = (tz - (iy - ix) * wx * wy) / iz
        px_, py_, pz_ = wx + h * k1x, wy + h * k1y, wz + h * k1z
        k2x = (tx - (iz - iy) * py_ * pz_) / ix
        k2y = (ty - (ix - iz) * pz_ * px_) / iy
        k2z = (tz - (iy - ix) * px_ * py_) / iz
        nx = wx + 0.5 * h * (k1x + k2x)
        ny = wy + 0.5 * h * (k1y + k2y)
        nz = wz + 0.5 * h * (k1z + k2z)
        o[0], o[1], o[2] = nx, ny, nz
        mx, my, mz = 0.25 * h * (wx + nx), 0.25 * h * (wy + ny), 0.25 * h * (wz + nz)
        a0 = qw - qx * mx - qy * my - qzz * mz
        a1 = qx + qw * mx + qy * mz - qzz * my
        a2 = qy + qw * my - qx * mz + qzz * mx
        a3 = qzz + qw * mz + qx * my - qy * mx
        s = 1.0 / math.sqrt(a0 * a0 + a1 * a1 + a2 * a2 + a3 * a3)
        self._q = (a0 * s, a1 * s, a2 * s, a3 * s)
        # the wheel spins freely
        if self._iw > 0:
            self._ww += h * (tw - self._bearing(self._ww)) / self._iw
        self._phi += h * self._ww
        # floor: the rim's lowest point
        qw, qx, qy, qzz = self._q
        r20 = 2.0 * (qx * qzz - qw * qy)
        r21 = 2.0 * (qy * qzz + qw * qx)
        st = math.sqrt(r20 * r20 + r21 * r21)
        z_low = p[2] - self._R * st
        if z_low < 0.0:
            # the rim's lowest point: touch down if it moves into the floor, else lift it out
            ux, uy = (-r20 / st, -r21 / st) if st > 1e-12 else (0.0, 0.0)
            rx, ry, rz = self._R * ux, self._R * uy, 0.0
            wx, wy, wz = o[0], o[1], o[2]
            # body-frame velocity of that point, then its world z component
            bvx, bvy, bvz = wy * rz - wz * ry, wz * rx - wx * rz, wx * ry - wy * rx
            vz_pt = v[2] + r20 * bvx + r21 * bvy + (1.0 - 2.0 * (qx * qx + qy * qy)) * bvz
            if vz_pt < 0.0:
                self._touch_down()
            else:
                p[2] -= z_low
        elif not self._collider.empty:
            r22 = 1.0 - 2.0 * (qx * qx + qy * qy)
            r02 = 2.0 * (qx * qzz + qw * qy)
            r12 = 2.0 * (qy * qzz - qw * qx)
            hits = self._collider.collide((p[0], p[1], p[2]), (r02, r12, r22))
            self._respond_air(hits)

    def _bearing(self, ww: float) -> float:
        if ww > 0:
            return self._tbear
        if ww < 0:
            return -self._tbear
        return 0.0

    def _touch_down(self) -> None:
        """Airborne -> on the floor: land flat, or on the rim's lowest point."""
        q = self._q
        rm = rotation_matrix(q)
        p, v, o = self._p, self._v, self._om
        r20, r21, r22 = rm[2]
        st = math.hypot(r20, r21)
        wxw = rm[0][0] * o[0] + rm[0][1] * o[1] + rm[0][2] * o[2]
        wyw = rm[1][0] * o[0] + rm[1][1] * o[1] + rm[1][2] * o[2]
        wzw = rm[2][0] * o[0] + rm[2][1] * o[1] + rm[2][2] * o[2]
        if st < self._flat_sin:
            self._mode = _FLAT
            self._face = 1.0 if r22 >= 0 else -1.0
            self._psi = math.atan2(rm[1][0], rm[0][0])
            self._r = wzw
            p[2] = 0.0
            v[2] = 0.0
            self._sliding = False
            self._event(EventKind.TOUCH_DOWN, (p[0], p[1], 0.0), "flat")
            return
        ux, uy = -r20 / st, -r21 / st
        beta = math.atan2(ux, -uy)
        th = math.acos(max(-1.0, min(1.0, r22)))
        cb, sb = math.cos(beta), math.sin(beta)
        psi = math.atan2(rm[1][0] * cb + rm[1][1] * sb, rm[0][0] * cb + rm[0][1] * sb)
        rr = self._R
        # contact point: CG + R * (R_w u)
        cxw = p[0] + rr * (rm[0][0] * ux + rm[0][1] * uy)
        cyw = p[1] + rr * (rm[1][0] * ux + rm[1][1] * uy)
        czw = p[2] + rr * (rm[2][0] * ux + rm[2][1] * uy)
        # velocity of the body point at the contact
        dx, dy, dz = cxw - p[0], cyw - p[1], czw - p[2]
        vcx = v[0] + wyw * dz - wzw * dy
        vcy = v[1] + wzw * dx - wxw * dz
        cp, sp_ = math.cos(psi), math.sin(psi)
        vf = vcx * cp + vcy * sp_
        vl = -vcx * sp_ + vcy * cp
        # inelastic impact: angular momentum about the contact line is kept
        ip = cb * cb * self._ixx + sb * sb * self._iyy + self._m * rr * rr
        l_spin = self._ixx * o[0] * cb + self._iyy * o[1] * sb
        rx, ry, rz = -dx, -dy, -dz
        l_orb = self._m * ((ry * v[2] - rz * v[1]) * cp + (rz * v[0] - rx * v[2]) * sp_)
        thd = (l_spin + l_orb) / ip
        self._enter_rim(beta, cxw, cyw, psi, th, thd, vf, wzw, vl)
        self._event(EventKind.TOUCH_DOWN, (cxw, cyw, 0.0), "rim")
        if math.hypot(vf - self._ww * self._Rr, vl) > self._stick:
            self._sliding = True
            self._event(EventKind.SLIDE, (cxw, cyw, 0.0), "touched down skidding")

    def _respond_air(self, hits: list[Hit]) -> None:
        now = {h_.box for h_ in hits}
        p, v = self._p, self._v
        for hit in hits:
            nx, ny, nz = hit.normal
            p[0] += hit.depth * nx
            p[1] += hit.depth * ny
            p[2] += hit.depth * nz
            vn = v[0] * nx + v[1] * ny + v[2] * nz
            if vn < 0.0:
                k = (1.0 + self._rest) * vn
                v[0] -= k * nx
                v[1] -= k * ny
                v[2] -= k * nz
            if hit.box not in self._touching:
                self._event(EventKind.COLLISION, hit.point, self.world.boxes[hit.box].name)
        self._touching = now

    # -- flat -----------------------------------------------------------------------------------------
    def _step_flat(self, h: float, f0: float, f1: float, f2: float, f3: float, qz: float,
                   tw: float) -> None:
        n = self._face
        u = f0 + f1 + f2 + f3
        big_w = self._W
        normal = big_w - n * u
        self._normal = max(normal, 0.0)
        p, v = self._p, self._v
        if normal < 0.0:
            self._lift_off_flat()
            return
        xs, ys = self._xs, self._ys
        pxm = f0 * xs[0] + f1 * xs[1] + f2 * xs[2] + f3 * xs[3]
        pym = f0 * ys[0] + f1 * ys[1] + f2 * ys[2] + f3 * ys[3]
        pmag = math.hypot(pxm, pym)
        rr = self._R
        ux = uy = 0.0
        if pmag > 1e-12:
            ux, uy = -n * pxm / pmag, -n * pym / pmag
        if pmag > 1e-12 and n * u * rr + pmag - big_w * (rr - self._cgx * ux
                                                         - self._cgy * uy) > 0.0:
            beta = math.atan2(ux, -uy)
            rm = rotation_matrix(self._flat_q())
            cxw = p[0] + rr * (rm[0][0] * ux + rm[0][1] * uy)
            cyw = p[1] + rr * (rm[1][0] * ux + rm[1][1] * uy)
            psi = self._psi + beta if n > 0 else self._psi - beta
            th = 0.0 if n > 0 else math.pi
            cp, sp_ = math.cos(psi), math.sin(psi)
            vf = v[0] * cp + v[1] * sp_
            vl = -v[0] * sp_ + v[1] * cp
            self._enter_rim(beta, cxw, cyw, psi, th, 0.0, vf, self._r, vl)
            if math.hypot(vf - self._ww * self._Rr, vl) > self._stick:
                self._sliding = True
                self._event(EventKind.SLIDE, (cxw, cyw, 0.0), "tilted up skidding")
            return
        # sliding on the face with Coulomb friction
        m = self._m
        cd = self._cd
        vx = v[0] - h * cd * v[0] / m
        vy = v[1] - h * cd * v[1] / m
        dv = h * self._mu * normal / m
        sp = math.hypot(vx, vy)
        if sp <= dv:
            vx = vy = 0.0
            self._friction = 0.0
        else:
            vx -= dv * vx / sp
            vy -= dv * vy / sp
            self._friction = self._mu * normal
        v[0], v[1], v[2] = vx, vy, 0.0
        p[0] += h * vx
        p[1] += h * vy
        p[2] = 0.0
        # turning against the face's Coulomb friction (uniform pressure: 2/3 mu N R)
        r = _coulomb(self._r + h * n * qz / self._izz,
                     h * (2.0 / 3.0) * self._mu * normal * rr / self._izz)
        self._r = r
        self._psi += h * r
        if self._iw > 0:
            self._ww += h * (tw - self._bearing(self._ww)) / self._iw
        self._phi += h * self._ww
        if not self._collider.empty:
            self._respond_air(self._collider.collide((p[0], p[1], 0.0), (0.0, 0.0, n)))
            p[2] = v[2] = 0.0

    def _flat_q(self) -> tuple[float, float, float, float]:
        q = quat_about_z(self._psi)
        return q if self._face > 0 else qmul(q, (0.0, 1.0, 0.0, 0.0))

    def _lift_off_flat(self) -> None:
        q = self._flat_q()
        self._mode = _AIR
        self._q = q
        self._om = [0.0, 0.0, self._face * self._r]
        self._v[2] = 0.0
        self._p[2] = 0.0
        self._sliding = False
        self._event(EventKind.LIFT_OFF, (self._p[0], self._p[1], 0.0), "from flat")

    # -- rim: pivot and upright -------------------------------------------------------------------------
    def _enter_rim(self, beta: float, cx: float, cy: float, psi: float, th: float, thd: float,
                   vf: float, r: float, vl: float) -> None:
        self._mode = _RIM
        self._beta = beta
        cb, sb = math.cos(beta), math.sin(beta)
        # rotor positions in the contact frame C (x_C along the rim tangent, y_C = -u)
        self._xc = tuple(cb * x + sb * y for x, y in zip(self._xs, self._ys, strict=True))
        self._yc = tuple(-sb * x + cb * y for x, y in zip(self._xs, self._ys, strict=True))
        self._ixc = cb * cb * self._ixx + sb * sb * self._iyy
        self._izc = self._izz
        # the CG in the contact frame: y_C (in plane, from the centre) and z_C (along the axle)
        self._cg_yc = -sb * self._cgx + cb * self._cgy
        lp = self._R + self._cg_yc
        self._L = math.hypot(lp, self._cgz)
        self._dl = math.atan2(self._cgz, lp)
        if self._cg_yc != 0.0:
            self._sup = pendulum.Support.of(self.vehicle, cg_height=lp)
            self._sup_torque, self._sup_after = self._sup.torque, self._sup.engaged_after
        self._cx, self._cy = cx, cy
        self._psi, self._th, self._thd = psi, th, thd
        self._vf, self._r, self._sd = vf, r, vl
        self._engaged = abs(th - _HALF_PI) < 1e-9
        self._sliding = False
        self._cache_n = -1

    def _step_rim(self, h: float, f0: float, f1: float, f2: float, f3: float, qz: float,
                  tw: float) -> None:
        th, thd, vf, r = self._th, self._thd, self._vf, self._r
        s, c = math.sin(th), math.cos(th)
        m, rr, big_w = self._m, self._Rr, self._W
        # the CG: distance L from the contact at angle theta + dl (dl from an offset along
        # the axle); sg, cg_ its sine and cosine (= s, c with the CG at the wheel centre)
        l_ = self._L
        if self._dl != 0.0:
            sg, cg_ = math.sin(th + self._dl), math.cos(th + self._dl)
        else:
            sg, cg_ = s, c
        xc, yc = self._xc, self._yc
        u = f0 + f1 + f2 + f3
        # thrust moment about the CG (rotor arms in the wheel plane, about the CG's)
        m_c = f0 * yc[0] + f1 * yc[1] + f2 * yc[2] + f3 * yc[3] - u * self._cg_yc
        yaw_t = -s * (f0 * xc[0] + f1 * xc[1] + f2 * xc[2] + f3 * xc[3]) + c * qz
        fy_thr = -u * s
        fz = u * c
        dx_, dy_ = self._dist if self._dist_sigma > 0.0 else (0.0, 0.0)
        # support of the horn gimbals while upright
        ms = self._sup_torque(th, thd, True) if self._engaged else 0.0
        if self._dist_torque > 0.0:   # floor irregularity: about the pivot line and the vertical
            ms += self._dist_t[0]
            yaw_t += self._dist_t[1]
        if self._fc_on and self._normal > 0.0:
            # the rim sinks d = N/k into the floor; the floor's damping over the contact patch
            # (half-length a = sqrt(2 R d)) resists the pivot: c a^2 / 3 per rad/s
            a2 = 2.0 * self._R * self._normal / self._fc_k
            ms -= self._fc_c * a2 / 3.0 * thd
        th_before = th
        mg = self._iw * self._ww * r * s                       # gyroscopic tip of the wheel
        fy = fy_thr - m * vf * r + m * r * r * l_ * cg_ + dy_  # lateral, with pseudo-forces
        ip = self._ixc + m * l_ * l_
        lin_drag = self._cd + (self._cg if self._engaged else 0.0)
        mu = self._mu
        ww = self._ww
        sliding = self._sliding
        if sliding and (self._crossed or math.hypot(vf - ww * rr, self._sd) < self._stick):
            sliding = False   # try to stick again; the cone check below decides
            tentative = True
        else:
            tentative = False
        if not sliding:
            mc_tot = m_c + ms + mg
            thdd = (mc_tot + l_ * cg_ * fz - l_ * sg * fy - big_w * l_ * cg_) / ip
            normal = m * (l_ * cg_ * thdd - l_ * sg * thd * thd) - fz + big_w
            if normal <= 0.0:
                self._lift_off_rim(normal)
                return
            lat = m * (-l_ * sg * thdd - l_ * cg_ * thd * thd) - fy
            # rolling: Coulomb rolling resistance and bearing friction as a stop
            drive = tw / rr + dx_ - lin_drag * vf
            vn = vf + h * drive / self._meff
            stop = h * (self._crr * normal + self._tbear / rr) / self._meff
            vn = _coulomb(vn, stop)
            lon = m * (vn - vf) / h + lin_drag * vf - dx_
            if lon * lon + lat * lat > (mu * normal) ** 2:
                sliding = True
                fm = math.hypot(lon, lat)
                self._slip_dir = (lon / fm, lat / fm)
                if not tentative:
                    self._event(EventKind.SLIDE, (self._cx, self._cy, 0.0),
                                "friction cone violated")
            else:
                if tentative:
                    self._event(EventKind.STICK, (self._cx, self._cy, 0.0), "slip stopped")
                self._friction = math.hypot(lon, lat)
                self._normal = normal
                self._sd = 0.0
                vf_new = vn
                ww_new = vn / rr
        if sliding:
            sx, sy = vf - ww * rr, self._sd
            sm = math.hypot(sx, sy)
            if sm > 1e-9:
                dxs, dys = -sx / sm, -sy / sm
            else:
                dxs, dys = self._slip_dir
            kk = l_ * (-cg_ + sg * mu * dys)
            bb = -m * l_ * sg * thd * thd - fz + big_w
            den = self._ixc - kk * m * l_ * cg_
            thdd = (m_c + ms + mg + kk * bb) / den
            normal = m * l_ * cg_ * thdd + bb
            if normal <= 0.0:
                self._lift_off_rim(normal)
                return
            fr = mu * normal
            self._normal = normal
            self._friction = fr
            # lateral: CG acceleration, then the contact's
            ycg = (fy + fr * dys) / m
            sdd = ycg + l_ * sg * thdd + l_ * cg_ * thd * thd
            self._sd += h * sdd
            vf_new = vf + h * (fr * dxs - lin_drag * vf + dx_) / m
            rrm = self._crr * normal * rr + self._tbear
            ww_new = ww + h * (tw - fr * dxs * rr - (rrm if ww > 0 else -rrm if ww < 0 else 0.0)) \
                / self._iw if self._iw > 0 else vf_new / rr
            # the slip reversed within the step: try to stick at the next one
            self._crossed = (vf_new - ww_new * rr) * sx + self._sd * sy < 0.0
            self._sliding = True
        else:
            self._sliding = False
            self._crossed = False
        # yaw about the vertical through the contact
        iv = (self._izc + m * l_ * l_) * cg_ * cg_ + self._iyaw * s * s
        rn = r + h * (yaw_t - self._tdamp * r) / iv
        rn = _coulomb(rn, h * self._ttr * normal / big_w / iv)
        # integrate (semi-implicit)
        thd += h * thdd
        th += h * thd
        psi = self._psi + h * rn
        cp, sp_ = math.cos(psi), math.sin(psi)
        self._cx += h * (vf_new * cp - self._sd * sp_)
        self._cy += h * (vf_new * sp_ + self._sd * cp)
        self._psi, self._r, self._vf, self._ww = psi, rn, vf_new, ww_new
        self._phi += h * ww_new
        self._th, self._thd = th, thd
        # support engagement and tip-over
        engaged = self._sup_after(self._engaged, th_before, th)
        if self._engaged and not engaged:
            side = "far side" if th > _HALF_PI else "back to the face"
            self._event(EventKind.TIP_OVER, (self._cx, self._cy, 0.0), side)
        self._engaged = engaged
        if th <= 0.0 or th >= math.pi:
            self._land_flat(th)
            return
        if not self._collider.empty:
            self._respond_rim()

    def _rim_q(self) -> tuple[float, float, float, float]:
        return qmul(qmul(quat_about_z(self._psi), quat_about_x(self._th)), quat_about_z(-self._beta))

    def _rim_full(self) -> tuple[float, ...]:
        th, psi, l_ = self._th, self._psi, self._L
        s, c = math.sin(th + self._dl), math.cos(th + self._dl)
        cp, sp_ = math.cos(psi), math.sin(psi)
        # CG = contact + Rz(psi) (0, L cos(th + dl), L sin(th + dl))
        ox, oy, oz = -sp_ * l_ * c, cp * l_ * c, l_ * s
        px, py, pz = self._cx + ox, self._cy + oy, oz
        wxw, wyw, wzw = self._thd * cp, self._thd * sp_, self._r
        vx = self._vf * cp - self._sd * sp_ + (wyw * oz - wzw * oy)
        vy = self._vf * sp_ + self._sd * cp + (wzw * ox - wxw * oz)
        vz = wxw * oy - wyw * ox
        q = self._rim_q()
        rm = rotation_matrix(q)
        bx = rm[0][0] * wxw + rm[1][0] * wyw + rm[2][0] * wzw
        by = rm[0][1] * wxw + rm[1][1] * wyw + rm[2][1] * wzw
        bz = rm[0][2] * wxw + rm[1][2] * wyw + rm[2][2] * wzw
        return (px, py, pz, vx, vy, vz, *q, bx, by, bz)

    def _lift_off_rim(self, normal: float) -> None:
        st = self._rim_full()
        self._mode = _AIR
        self._p = list(st[0:3])
        self._v = list(st[3:6])
        self._q = (st[6], st[7], st[8], st[9])
        self._om = list(st[10:13])
        self._normal = 0.0
        was = "upright" if self._engaged else "pivot"
        self._engaged = False
        self._sliding = False
        self._event(EventKind.LIFT_OFF, (self._cx, self._cy, 0.0), f"from {was}")

    def _land_flat(self, th: float) -> None:
        self._td_rate = abs(self._thd)
        st = self._rim_full()
        rm = rotation_matrix((st[6], st[7], st[8], st[9]))
        self._mode = _FLAT
        self._face = 1.0 if th <= 0.0 else -1.0
        self._psi = math.atan2(rm[1][0], rm[0][0])
        self._p = [st[0], st[1], 0.0]
        self._v = [st[3], st[4], 0.0]
        self._engaged = False
        self._sliding = False
        self._event(EventKind.TOUCH_DOWN, (self._cx, self._cy, 0.0),
                    "flat" if th <= 0.0 else "flat, upside down", self._td_rate)

    def _respond_rim(self) -> None:
        th, psi, l_ = self._th, self._psi, self._L
        s, c = math.sin(th), math.cos(th)
        cp, sp_ = math.cos(psi), math.sin(psi)
        sg, cg_ = math.sin(th + self._dl), math.cos(th + self._dl)
        cg = (self._cx - sp_ * l_ * cg_, self._cy + cp * l_ * cg_, l_ * sg)
        axis = (sp_ * s, -cp * s, c)
        hits = self._collider.collide(cg, axis)
        now = {h_.box for h_ in hits}
        for hit in hits:
            nx, ny, _ = hit.normal
            nh = math.hypot(nx, ny)
            if nh < 1e-6:
                continue
            nx, ny = nx / nh, ny / nh
            self._cx += hit.depth * nx
            self._cy += hit.depth * ny
            # contact point velocity into the box
            into = (self._vf * cp - self._sd * sp_) * nx + (self._vf * sp_ + self._sd * cp) * ny
            if into < 0.0:
                k = (1.0 + self._rest) * into
                self._vf -= k * (cp * nx + sp_ * ny)
                self._sd -= k * (-sp_ * nx + cp * ny)
                if not self._sliding:
                    self._sd = 0.0
                    self._ww = self._vf / self._Rr
            # yawing into the box stops the turn
            px, py = hit.point[0] - self._cx, hit.point[1] - self._cy
            if self._r * (-py * nx + px * ny) < 0.0:
                self._r = 0.0
            if hit.box not in self._touching:
                self._event(EventKind.COLLISION, hit.point, self.world.boxes[hit.box].name)
        self._touching = now

    # -- bookkeeping ----------------------------------------------------------------------------------
    def _event(self, kind: EventKind, point: tuple[float, float, float], detail: str,
               rate: float | None = None) -> None:
        if len(self._events) >= _EVENT_CAP:
            del self._events[0]
        self._events.append(ContactEvent(kind, self._n * self.h, point, self.mode, detail,
                                         rate))
        self._cache_n = -1

    def _full(self) -> tuple[float, ...]:
        """(p, v, q, body rates) of the rigid body, whatever the coordinates."""
        if self._cache_n == self._n:
            return self._cache
        if self._mode == _AIR:
            st: tuple[float, ...] = (*self._p, *self._v, *self._q, *self._om)
        elif self._mode == _FLAT:
            q = self._flat_q()
            st = (self._p[0], self._p[1], 0.0, self._v[0], self._v[1], 0.0, *q,
                  0.0, 0.0, self._face * self._r)
        else:
            st = self._rim_full()
        self._cache, self._cache_n = st, self._n
        return st

    def state_vector(self) -> F64:
        """[p(3), v(3), q(4), body rates(3), wheel angle, wheel rate, rotor speeds(4)]."""
        return np.array([*self._full(), self._phi, self._ww, *self._w])

    @property
    def gyro_bias(self) -> tuple[float, float, float]:
        """The IMU's gyro bias, body FLU [rad/s] (truth): what a flight controller sensing
        this plant adds to the body rates."""
        return self.truth.gyro_bias

    @classmethod
    def from_config(cls, cfg: Config, world: World | None = None) -> Plant:
        """A plant from a whole :class:`rqd.config.Config` (the nominal vehicle with
        fakes.truth, fakes.plant_rate, seed)."""
        return cls(cfg.vehicle, rate=cfg.fakes.plant_rate, world=world, seed=cfg.fakes.seed,
                   truth=cfg.fakes.truth)


if TYPE_CHECKING:
    def _is_a_plant_port(p: Plant) -> PlantPort:
        return p  # mypy checks that Plant implements the whole PlantPort
