"""Computed-torque transition between lying flat (theta = 0) and upright (theta = pi/2).

Eqs. 6-8 with the full pivot inertia I_p = I_c + m l^2 (:mod:`rqd.controllers.pendulum`):
    tau = I_p tau' + m g l cos(theta) - M_s(theta_d, theta_d', engaged),
    tau' = theta_d'' + k_v (theta_d' - theta') + k_p (theta_d - theta),
along a minimum-jerk (quintic) reference from the starting angle to the target over
``controllers.transition.duration``. tau becomes F1 = F4 = tau / (2 H) (allocation).

The upright support M_s (pendulum.Support, the same function the plant integrates): standing,
the horn gimbals hold the vehicle at pi/2 with up to m g w/2 (0.88 N m here) until the tilt
passes the footprint window atan(w/2 / l) (about 18 deg). Lying down, a real vehicle has to
push deliberately past that moment (about 1.7 N reversed on each of rotors 1 and 4, well
within their reverse limit) and keep pushing against it inside the window; a controller that
ignores it stays propped up while its reference runs away and aborts on the tracking error.
So M_s is part of the computed-torque model, *evaluated along the reference* (desired
compensation), not at the measured angle: the support is a stiff constraint (k_s = 300 N m/rad;
the attitude noise of 0.002 rad alone would make 0.6 N m of torque noise). Whether it is
engaged follows the measured angle through the plant's own rule (Support.engaged_after):
engaged at the start of a lie-down that begins inside the window, let go beyond it, taken
again at upright. This is the push-off, with no separate phase: once the reference has left
upright by m g w / (2 k_s) (3 mrad) the feedforward is the whole support moment, the vehicle
breaks out and follows the reference. Leaving the window the support drops at once and the
needed torque jumps by m g w/2, from reversed to forward thrust; the rotors need about
``release_lead`` (their lag through the reversal plus the attitude delay) to follow, so the
feedforward lets go when theta + theta' release_lead leaves the window. Standing up, the
support only engages in the last few mrad, where the reference-evaluated spring agrees with
the gimbals catching the vehicle. The floor-force limits below use the same M_s in theta''.

Friction: holding still at theta near 29 deg needs mu >= 0.62 with l/H = 0.69 (thrust tilted
with the body), so lying down (which has to slow down and, after a disturbance, hold there)
is only feasible when contact.friction * friction_margin exceeds that; the default margin is
0.85 (mu 0.68 used of 0.8).

Touchdown: lying down, once theta <= floor_angle the vehicle is on the floor: the rate there
is the touchdown rate (checked against touchdown_rate_max), and from then on the lift is kept
between 0 and floor_hold times the gravity hold m g l cos(theta), ramped to zero over
done_time, so the rotors hand the weight to the floor instead of lifting the vehicle back onto
its rim (floor_hold < 1: a vehicle whose weight moment is a little less than the model's, a CG
nearer the pivot, is not tipped up again). The reference
aims 2 floor_angle below the floor (the floor stops it there), and the integral keeps working
until the floor is reached: rotors a few % stronger than the model's would otherwise hold the
vehicle a few mm off the floor.

Limits (each reported in Status.saturated when it binds):
- rotor thrust: the pair's torque range, reversed spin for negative torque ("thrust");
- contact: with the pendulum's own acceleration, the floor force at the rim is
  R_z = m (l th'' cos th - l th'^2 sin th) - F cos th + m g and
  R_x = -m (l th'' sin th + l th'^2 cos th) + F sin th, both affine in the total thrust F.
  F is kept where R_z >= normal_force_min m g (the pivot does not lift; this also bounds the
  vertical thrust F cos th below m g) and |R_x| <= mu R_z with mu = contact.friction *
  friction_margin (the pivot does not slide) ("contact");
- overshoot: when the stopping angle theta + |theta'| 2 T_m + theta'^2 / (2 |a_brake|) under
  the strongest braking the limits allow (T_m the rotor time constant) passes the target, the
  controller brakes at once ("brake"); T_m is at least ``brake_lag`` / 2 (a true motor lag
  longer than the model's, an ESC's reversal delay).
Stale measurements: the reference runs on the time in which theta was fresh. A step whose
measurement is stale (``fresh=False``: the pivot-angle filter has had no attitude for longer
than its timeout) repeats the last command, does not advance the reference and judges no
tracking error; only the timeout still runs. Theta and the rotors share the flight
controller's link, so a gap in one is a gap in the other, and a vehicle whose attitude stalls
is not one that has left its reference (the fakes' plant even freezes with it).

Robustness: the model's torque is only as good as m, H_g, I_p and k_f; a centre of gravity off
its estimate (along the axle it moves the balance point off pi/2 by atan(e / H_g)) or wrong
thrust coefficients leave a torque the computed torque does not know. An integral of the
angle error, k_i I_p int(theta_d - theta), added to tau, estimates it (a disturbance observer
of the constant kind; k_i < k_p k_v keeps the loop stable). It integrates once the reference
has arrived (a constant torque error shows as the offset the vehicle settles at; during the
profile the tracking transient would wind it up), on fresh steps only, not on the gimbals
(within their engage angle of upright, the support carries the load), not on the floor, and
not while the thrust is saturated in the direction it would grow (anti-windup); it is kept within
``integral_limit`` m g l and carried over an abort (the vehicle has not changed). Lying down,
on the floor the integral lets go over done_time: the floor takes the load.

Completion: |theta - target| <= done_angle and |theta'| <= done_rate for done_time, and
standing up, the gimbals holding (the support engaged at the measured angle: a vehicle left
short of upright falls back once the rotors let go), lying down, the floor reached
(floor_angle). Abort on
timeout, on overshoot past overshoot_limit, or when the tracking error exceeds abort_error
(or the thrust stays saturated for abort_saturated_time while the error grows): a new
reference then heads back to the side the transition started from (given max(timeout,
2 duration) to get there, else "failed").
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray

from rqd.config.controllers import Transition as TransitionConfig
from rqd.config.vehicle import Vehicle
from rqd.controllers import allocation, pendulum
from rqd.controllers.base import Status, all_finite

F64 = NDArray[np.float64]
Target = Literal["upright", "flat"]
Phase = Literal["idle", "running", "done", "aborting", "aborted", "failed"]
UPRIGHT = math.pi / 2
FLAT = 0.0


@dataclass(frozen=True)
class TransitionCommand:
    """Rotor thrusts [N] (F1..F4, negative = reversed), the pivot torque [N m] they make,
    the reference angle/rate [rad, rad/s] and the controller's phase."""

    thrusts: F64
    torque: float
    theta_ref: float
    rate_ref: float
    phase: Phase


def min_jerk(theta0: float, theta1: float, duration: float,
             tau: float) -> tuple[float, float, float]:
    """Quintic (minimum-jerk) profile: (theta, rate, accel) at tau [s] into ``duration``."""
    s = min(max(tau / duration, 0.0), 1.0)
    d = theta1 - theta0
    pos = theta0 + d * (10 * s**3 - 15 * s**4 + 6 * s**5)
    if tau <= 0 or tau >= duration:
        return pos, 0.0, 0.0
    vel = d * (30 * s**2 - 60 * s**3 + 30 * s**4) / duration
    acc = d * (60 * s - 180 * s**2 + 120 * s**3) / duration**2
    return pos, vel, acc


def contact_force(vehicle: Vehicle, theta: float, rate: float, thrust: float,
                  support: float = 0.0) -> tuple[float, float]:
    """Floor reaction at the rim (R_x horizontal, R_z vertical) [N] for total thrust [N] of
    rotors 1 and 4, with theta'' from Eq. 6 under the support moment [N m]."""
    m, g, l_ = vehicle.mass, vehicle.gravity, vehicle.geometry.pivot_to_cg
    acc = pendulum.angular_acceleration(vehicle, theta,
                                        thrust * vehicle.geometry.pivot_to_thrust, support)
    c, s = math.cos(theta), math.sin(theta)
    rz = m * (l_ * acc * c - l_ * rate * rate * s) - thrust * c + m * g
    rx = -m * (l_ * acc * s + l_ * rate * rate * c) + thrust * s
    return rx, rz


def contact_ok(vehicle: Vehicle, theta: float, rate: float, thrust: float,
               mu: float, normal_min: float = 0.0, support: float = 0.0) -> bool:
    """True when the pivot holds: R_z >= normal_min and |R_x| <= mu R_z."""
    rx, rz = contact_force(vehicle, theta, rate, thrust, support)
    return rz >= normal_min - 1e-9 and abs(rx) <= mu * rz + 1e-9


class TransitionController:
    """Stand up or lie down: ``start(target, theta, rate, t)``, then ``compute((theta, rate),
    target, t)`` each loop. A target different from the last one requested starts a new
    transition from the measured state; repeating the same target after an abort does not
    retry (``reset`` or a different target first)."""

    def __init__(self, cfg: TransitionConfig, vehicle: Vehicle) -> None:
        self.cfg = cfg
        self.vehicle = vehicle
        self.mu = vehicle.contact.friction * cfg.friction_margin
        self.normal_min = cfg.normal_force_min * vehicle.weight
        self.inertia = pendulum.pivot_inertia(vehicle)
        self.support = pendulum.Support.of(vehicle)
        self.tau_min, self.tau_max = allocation.transition_torque_range(vehicle)
        self.reset(None)

    # --- interface ------------------------------------------------------------------------
    def reset(self, state: tuple[float, float] | None) -> None:
        """Back to idle; the next compute with a target starts a transition."""
        self.phase: Phase = "idle"
        self.target: Target | None = None
        self.origin: Target | None = None
        self.requested: Target | None = None
        self.reason = "idle"
        self.max_overshoot = 0.0
        self.touchdown_rate: float | None = None
        self.engaged = False
        self.theta_last: float | None = None
        self.last_cmd: TransitionCommand | None = None
        self.held = 0.0
        """[s] time the reference has been held on stale measurements in this leg"""
        self.integral = 0.0
        """[N m] the integral action's torque (see the module docstring)"""

    def start(self, target: Target, theta: float, rate: float, t: float) -> None:
        """Begin a transition to ``target`` from the measured angle [rad] at time t [s]."""
        self.origin = "flat" if target == "upright" else "upright"
        self.requested = target
        # lying down from inside the footprint starts on the support; standing up starts free
        d = abs(theta - UPRIGHT)
        sup = self.support
        self.engaged = d <= sup.window if target == "flat" else d < sup.engage
        self.theta_last = theta
        self._begin(target, theta, t, "running")
        self.integral = 0.0
        self.max_overshoot = 0.0
        self.touchdown_rate = None

    def _begin(self, target: Target, theta: float, t: float, phase: Phase) -> None:
        self.target = target
        self.phase = phase
        self.t0 = t
        self.theta0 = min(max(theta, FLAT), UPRIGHT)
        self.goal = UPRIGHT if target == "upright" else FLAT
        self.in_band_since: float | None = None
        self.floor_since: float | None = None
        self.sat_since: float | None = None
        self.t_prev = t
        self.held = 0.0
        self.reason = "ok"

    def _abort(self, why: str, theta: float, t: float) -> None:
        back: Target = self.origin if self.origin is not None else "flat"
        self._begin(back, theta, t, "aborting")
        self.reason = f"aborted: {why}; returning {back}"

    def compute(self, measurement: tuple[float, float], reference: Target | None,
                t: float, fresh: bool = True) -> tuple[TransitionCommand, Status]:
        """One step: measurement (theta [rad], theta' [rad/s]) at time t [s], ``fresh`` unless
        its source has gone stale (then the last command holds); never raises."""
        try:
            theta, rate = float(measurement[0]), float(measurement[1])
        except (TypeError, ValueError, IndexError):
            return self._safe("bad input: measurement is not (theta, rate)")
        if not all_finite(theta, rate, t):
            return self._safe("bad input: theta, rate or time not finite")
        if reference is not None and reference != self.requested:
            self.start(reference, theta, rate, t)
        if self.phase == "idle" or self.target is None:
            return self._safe("idle: no transition requested", ok=True)
        if not fresh:
            return self._hold(theta, t)
        dt = max(0.0, t - self.t_prev)
        self.t_prev = t
        cmd, st = self._step(theta, rate, t, dt)
        self.last_cmd = cmd
        return cmd, st

    def _hold(self, theta: float, t: float) -> tuple[TransitionCommand, Status]:
        """A step on a stale measurement: the reference waits, the last command repeats."""
        dt = max(0.0, t - self.t_prev)
        self.held += dt
        self.t_prev = t
        # the timers of the band, the floor ramp and saturation also run on fresh time only
        if self.in_band_since is not None:
            self.in_band_since += dt
        if self.floor_since is not None:
            self.floor_since += dt
        if self.sat_since is not None:
            self.sat_since += dt
        if self.phase in ("running", "aborting"):
            self._deadline(theta, t)
        last = self.last_cmd
        cmd = (TransitionCommand(np.zeros(4), 0.0, self.theta0, 0.0, self.phase) if last is None
               else TransitionCommand(last.thrusts, last.torque, last.theta_ref, last.rate_ref,
                                      self.phase))
        ok = self.phase in ("running", "done")
        why = "" if self.reason == "ok" else f" ({self.reason})"
        return cmd, Status(ok=ok, reason=f"holding the last command: theta stale{why}")

    def _deadline(self, theta: float, t: float) -> bool:
        """Abort a leg past its timeout, fail an abort past its limit; True if it did."""
        c = self.cfg
        if self.phase == "aborting":
            limit = max(c.timeout, 2.0 * c.duration)
            if t - self.t0 > limit:
                self.phase = "failed"
                self.reason = f"failed: abort did not reach {self.target} within {limit} s"
                return True
        elif t - self.t0 > c.timeout:
            self._abort(f"timeout after {c.timeout} s", theta, t)
            return True
        return False

    def _safe(self, reason: str, ok: bool = False) -> tuple[TransitionCommand, Status]:
        return (TransitionCommand(np.zeros(4), 0.0, 0.0, 0.0, self.phase),
                Status(ok=ok, reason=reason))

    # --- the step -------------------------------------------------------------------------
    def _thrust_bounds(self, theta: float, rate: float,
                       support: float = 0.0) -> tuple[float, float, list[str]]:
        """Interval of total thrust F (rotors 1 + 4) that keeps the contact, and rotor limits,
        under the support moment [N m]."""
        h = self.vehicle.geometry.pivot_to_thrust
        lo, hi = self.tau_min / h, self.tau_max / h
        # R_x, R_z affine in F: evaluate at two points
        rx0, rz0 = contact_force(self.vehicle, theta, rate, 0.0, support)
        rx1, rz1 = contact_force(self.vehicle, theta, rate, 1.0, support)
        drx, drz = rx1 - rx0, rz1 - rz0
        clo, chi = -math.inf, math.inf
        # each constraint c0 + c1 F >= 0
        for c0, c1 in ((rz0 - self.normal_min, drz),
                       (self.mu * rz0 - rx0, self.mu * drz - drx),
                       (self.mu * rz0 + rx0, self.mu * drz + drx)):
            if abs(c1) < 1e-12:
                if c0 < 0:
                    clo, chi = math.inf, -math.inf
                continue
            root = -c0 / c1
            if c1 > 0:
                clo = max(clo, root)
            else:
                chi = min(chi, root)
        return max(lo, clo), min(hi, chi), [] if clo <= chi else ["contact"]

    def _step(self, theta: float, rate: float, t: float,
              dt: float = 0.0) -> tuple[TransitionCommand, Status]:
        c, v = self.cfg, self.vehicle
        tau_t = t - self.t0 - self.held
        th_d, w_d, a_d = self._reference(tau_t)
        sup_on, ms = self._support_moment(theta, rate, th_d, w_d)
        # overshoot bookkeeping
        if self.target == "upright":
            self.max_overshoot = max(self.max_overshoot, theta - UPRIGHT)
        tau_prime = a_d + c.kv * (w_d - rate) + c.kp * (th_d - theta)
        on_floor = self.goal == FLAT and (self.floor_since is not None
                                          or theta <= c.floor_angle)
        err = th_d - theta
        tau = self.inertia * tau_prime + pendulum.gravity_torque(v, theta) - ms + self.integral
        h = v.geometry.pivot_to_thrust
        f_lo, f_hi, sat = self._thrust_bounds(theta, rate, ms)
        f = self._brake_thrust(theta, rate, tau / h, f_lo, f_hi, sat)
        if on_floor:
            f = self._floor_thrust(theta, t, f)
        f, f_lo, f_hi = self._limit_thrust(f, f_lo, f_hi, sat)
        self._integrate(theta, err, dt, tau_t, f, f_lo, f_hi, sat, on_floor, sup_on)
        cmd_thr = allocation.transition_thrusts(v, f * h)
        sat += [s for s in cmd_thr.saturated if s not in sat]
        torque = float(cmd_thr.thrusts[0] + cmd_thr.thrusts[3]) * h
        status_reason = self._supervise(theta, rate, t, th_d, "thrust" in sat)
        cmd = TransitionCommand(thrusts=cmd_thr.thrusts, torque=torque, theta_ref=th_d,
                                rate_ref=w_d, phase=self.phase)
        ok = self.phase in ("running", "done")
        return cmd, Status(ok=ok, reason=status_reason, saturated=tuple(dict.fromkeys(sat)))

    def _reference(self, tau_t: float) -> tuple[float, float, float]:
        """The reference angle [rad], rate [rad/s] and acceleration [rad/s^2] at profile time
        tau_t [s]."""
        c = self.cfg
        # lying down aims 2 floor_angle below the floor, so that rotors a little stronger than
        # the model's cannot hold the vehicle just above it: the floor stops it
        aim = self.goal - 2.0 * c.floor_angle if self.goal == FLAT else self.goal
        return min_jerk(self.theta0, aim, c.duration, tau_t)

    def _support_moment(self, theta: float, rate: float, th_d: float,
                        w_d: float) -> tuple[bool, float]:
        """Follow the support's engagement at the measured angle; (whether the feedforward
        counts it, its moment M_s [N m] along the reference)."""
        last = theta if self.theta_last is None else self.theta_last
        self.engaged = self.support.engaged_after(self.engaged, last, theta)
        self.theta_last = theta
        # the support lets go at the window; the rotors need release_lead to follow
        sup_on = self.engaged and self.support.engaged_after(True, theta,
                                                             theta + rate * self.cfg.release_lead)
        return sup_on, self.support.torque(th_d, w_d, sup_on)

    def _brake_thrust(self, theta: float, rate: float, f: float, f_lo: float, f_hi: float,
                      sat: list[str]) -> float:
        """Overshoot prevention: the strongest braking thrust [N] toward the goal when the
        stopping angle passes it (appends "brake" to sat), else f."""
        c, v = self.cfg, self.vehicle
        direction = 1.0 if self.goal > self.theta0 else -1.0
        if direction * rate <= 0:
            return f
        f_brake = f_lo if direction > 0 else f_hi
        acc_brake = pendulum.angular_acceleration(v, theta, f_brake * v.geometry.pivot_to_thrust)
        if direction * acc_brake >= 0:
            return f
        # the rotors need about two time constants to reach the braking thrust, more
        # when the true lag is longer or an ESC reverses first (brake_lag)
        lag = max(2.0 * v.rotor.time_constant, c.brake_lag)
        stop = theta + direction * (abs(rate) * lag + rate * rate / (2 * abs(acc_brake)))
        if direction * (stop - self.goal) > c.done_angle:
            sat.append("brake")
            return f_brake
        return f

    def _floor_thrust(self, theta: float, t: float, f: float) -> float:
        """On the floor: never lift it again; hand the weight to the floor over done_time."""
        c, v = self.cfg, self.vehicle
        if self.floor_since is None:
            self.floor_since = t
        ramp = max(0.0, 1.0 - (t - self.floor_since) / max(c.done_time, 1e-3))
        return min(max(f, 0.0), c.floor_hold * ramp
                   * max(pendulum.gravity_torque(v, theta), 0.0) / v.geometry.pivot_to_thrust)

    def _limit_thrust(self, f: float, f_lo: float, f_hi: float,
                      sat: list[str]) -> tuple[float, float, float]:
        """(f, f_lo, f_hi) [N] with f clamped into the bounds ("thrust" or "contact" appended
        to sat when it binds)."""
        h = self.vehicle.geometry.pivot_to_thrust
        if f_lo > f_hi:  # contact cannot be kept: choose the side nearest the rotor limits
            f_lo = f_hi = min(max(f, self.tau_min / h), self.tau_max / h)
        if f < f_lo or f > f_hi:
            f_c = min(max(f, f_lo), f_hi)
            rotor_lo, rotor_hi = self.tau_min / h, self.tau_max / h
            if f_c in (rotor_lo, rotor_hi) and f_c != f:
                sat.append("thrust")
            elif f_c != f:
                sat.append("contact")
            f = f_c
        return f, f_lo, f_hi

    def _integrate(self, theta: float, err: float, dt: float, tau_t: float, f: float,
                   f_lo: float, f_hi: float, sat: list[str], on_floor: bool,
                   sup_on: bool) -> None:
        """Integral action on the angle error err [rad] over dt [s] (anti-windup: not while
        the thrust is pinned the way it would grow)."""
        c, v = self.cfg, self.vehicle
        if on_floor:
            # lying down, the floor takes the load at the end: the integral lets go over
            # done_time
            self.integral *= max(0.0, 1.0 - dt / max(c.done_time, 1e-3))
            return
        if not (c.ki > 0 and dt > 0 and tau_t >= c.duration):
            return
        pinned = ("thrust" in sat or "contact" in sat) and (
            (err > 0 and f >= f_hi - 1e-9) or (err < 0 and f <= f_lo + 1e-9))
        if pinned or (sup_on and abs(theta - UPRIGHT) < self.support.engage):
            return
        grow = self.integral + c.ki * self.inertia * err * dt
        lim = c.integral_limit * v.weight * v.geometry.pivot_to_cg
        self.integral = min(max(grow, -lim), lim)

    def _supervise(self, theta: float, rate: float, t: float, th_d: float,
                   thrust_sat: bool) -> str:
        c = self.cfg
        if self.phase in ("done", "aborted", "failed"):
            return self.reason
        # touchdown rate when arriving flat
        if self.goal == FLAT and theta <= c.floor_angle and self.touchdown_rate is None:
            self.touchdown_rate = abs(rate)
        if self._settled(self._in_band(theta, rate), t):
            return self.reason
        err = th_d - theta
        if thrust_sat and abs(err) > c.done_angle:
            if self.sat_since is None:
                self.sat_since = t
        else:
            self.sat_since = None
        if self.phase == "aborting":
            self._deadline(theta, t)
            return self.reason
        self._check_abort(theta, t, err, thrust_sat)
        return self.reason

    def _in_band(self, theta: float, rate: float) -> bool:
        """Whether the vehicle is at its goal: angle and rate within the done band, held by
        the gimbals standing up, on the floor lying down."""
        c = self.cfg
        if not (abs(theta - self.goal) <= c.done_angle and abs(rate) <= c.done_rate):
            return False
        if self.goal == UPRIGHT and not self.engaged:
            return False  # short of upright: the gimbals do not hold it yet
        # lying down ends on the floor, not held just above it
        return not (self.goal == FLAT and self.floor_since is None and self.phase == "running")

    def _settled(self, in_band: bool, t: float) -> bool:
        """Track the time in band; once done_time [s] in band, end the phase (done, or
        aborted when aborting) and return True."""
        if not in_band:
            self.in_band_since = None
            return False
        if self.in_band_since is None:
            self.in_band_since = t
        if not t - self.in_band_since >= self.cfg.done_time:
            return False
        if self.phase != "running":
            self.phase = "aborted"
            return True
        c = self.cfg
        self.phase = "done"
        self.reason = "done"
        if (self.goal == FLAT and self.touchdown_rate is not None
                and self.touchdown_rate > c.touchdown_rate_max):
            self.reason = (f"done; touchdown rate {self.touchdown_rate:.2f} rad/s "
                           f"above {c.touchdown_rate_max} rad/s")
        return True

    def _check_abort(self, theta: float, t: float, err: float, thrust_sat: bool) -> None:
        """Abort on overshoot, the deadline, the tracking error or a lasting saturation."""
        c = self.cfg
        if self.goal == UPRIGHT and theta - UPRIGHT > c.overshoot_limit:
            self._abort(f"overshoot {math.degrees(theta - UPRIGHT):.1f} deg past upright",
                        theta, t)
        elif self._deadline(theta, t):
            pass
        elif abs(err) > c.abort_error:
            self._abort(f"tracking error {abs(err):.2f} rad above {c.abort_error} rad"
                        + (" with thrust saturated" if thrust_sat else ""), theta, t)
        elif (self.sat_since is not None and t - self.sat_since >= c.abort_saturated_time):
            self._abort(f"thrust saturated for {t - self.sat_since:.2f} s", theta, t)
