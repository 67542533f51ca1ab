"""Controller tuning: rolling MPC, yaw-rate loop, transition, flight setpoints."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from rqd.config.base import Model

Vec4 = tuple[float, float, float, float]
Vec2 = tuple[float, float]


class Mpc(Model):
    """Linearised unicycle MPC, Eqs. 10-16. State [p_x, p_y, v, yaw], input [a, w]."""

    horizon: int = Field(20, ge=2, le=200, description="N, steps in the horizon [-]")
    dt: float = Field(0.05, gt=0, le=1.0, description="Step of the horizon [s]")
    q: Vec4 = Field((200.0, 200.0, 1.0, 5.0),
                    description="Diagonal of Q on the tracking error [along-track, cross-track, "
                                "v, yaw] (path frame; equal to [p_x, p_y, v, yaw] when the two "
                                "position weights are equal) [1/m^2, 1/m^2, s^2/m^2, 1/rad^2]")
    r: Vec2 = Field((0.5, 0.5), description="Diagonal of R on [a, w] [s^4/m^2, s^2/rad^2]")
    s: Vec4 = Field((400.0, 400.0, 2.0, 10.0), description="Diagonal of terminal weight S [-]")
    accel_max: float = Field(1.0, gt=0, le=20, description="|a| bound [m/s^2]")
    yaw_rate_max: float = Field(2.0, gt=0, le=20, description="|w| bound [rad/s]")
    speed_max: float = Field(0.6, gt=0, le=10, description="|v| bound [m/s]")
    max_iter: int = Field(400, ge=10, le=100000, description="OSQP iteration cap [-]")
    eps_abs: float = Field(1e-3, gt=0, le=1, description="OSQP absolute tolerance [-]")
    eps_rel: float = Field(1e-3, gt=0, le=1, description="OSQP relative tolerance [-]")
    time_limit: float = Field(0.01, gt=0, le=1, description="OSQP wall-time limit per solve [s]")
    polish: bool = Field(False, description="OSQP solution polishing (active-set refinement: "
                                           "solutions accurate to ~1e-6 for ~25 % more time)")
    formulation: Literal["path", "world"] = Field(
        "path", description="Error dynamics in the path frame (constant constraint matrix on "
                            "lines and arcs) or the world frame linearised about the reference")
    cost: Literal["ours", "paper"] = Field(
        "ours", description="'ours': R on the input's deviation from the reference's "
                            "feed-forward, Q on all four errors; 'paper': Eq. 16 as printed, "
                            "R on the input itself (||u||_R) and Q, S on position only (a "
                            "circle then pays for its own yaw rate: a steady offset)")
    corridor_weight: float = Field(1e3, gt=0, le=1e9,
                                   description="Penalty on corridor violation (soft constraint, "
                                               "quadratic and linear) [1/m^2, 1/m]")

    @model_validator(mode="after")
    def _weights(self) -> Mpc:
        if any(w < 0 for w in (*self.q, *self.s)) or any(w <= 0 for w in self.r):
            raise ValueError("q and s must be >= 0 and r > 0")
        return self


class Paths(Model):
    """Reference generation for rolling paths: speed profile and corner rounding."""

    accel: float = Field(0.3, gt=0, le=20, description="Speed-profile acceleration [m/s^2]")
    decel: float = Field(0.3, gt=0, le=20, description="Speed-profile deceleration [m/s^2]")
    corner_radius: float = Field(0.15, gt=0, le=10,
                                 description="Fillet radius at waypoint corners [m]")
    yaw_rate_fraction: float = Field(0.8, gt=0, le=1,
                                     description="Share of the MPC yaw-rate bound a path's "
                                                 "curvature may use at its speed [-]")
    max_turn: float = Field(2.6, gt=0, le=3.1,
                            description="Sharpest turn allowed at a waypoint [rad]")


class Corridor(Model):
    """Corridor (gap) constraints for the rolling MPC (experiment 4)."""

    margin: float = Field(0.005, ge=0, le=1, description="Clearance kept to the walls [m]")
    lead_in: float = Field(0.4, ge=0, le=10,
                           description="Distance before the entry over which the reference is "
                                       "moved into the corridor [m]")


class YawLoop(Model):
    """Yaw-rate loop: MPC yaw-rate demand -> yaw torque (Eq. 9)."""

    kp: float = Field(0.15, ge=0, le=100, description="Rate error gain [N m/(rad/s)]")
    ki: float = Field(0.3, ge=0, le=100, description="Rate integral gain [N m/rad]")
    integral_limit: float = Field(0.1, ge=0, le=10, description="Integrator clamp [N m]")
    resistance_estimate: float = Field(0.02, ge=0, le=10,
                                       description="Coulomb turning resistance feed-forward [N m]")
    damping_estimate: float = Field(0.01, ge=0, le=10,
                                    description="Viscous turning resistance feed-forward "
                                                "[N m/(rad/s)]")
    resistance_smoothing: float = Field(0.05, gt=0, le=10,
                                        description="Yaw rate over which the Coulomb "
                                                    "feed-forward changes sign [rad/s]")


class Transition(Model):
    """Computed-torque transition (Eqs. 6-8) between lying flat (0) and upright (pi/2)."""

    duration: float = Field(2.0, gt=0.1, le=30, description="Reference profile duration [s]")
    kp: float = Field(36.0, gt=0, le=1e4, description="k_p [1/s^2]")
    kv: float = Field(12.0, gt=0, le=1e3, description="k_v [1/s]")
    ki: float = Field(40.0, ge=0, le=1e4,
                      description="k_i [1/s^3]: integral action on the angle error, the "
                                  "estimate of a torque the model lacks (CG off its estimate, "
                                  "thrust coefficients); below k_p k_v for stability; 0: off")
    integral_limit: float = Field(0.3, ge=0, le=1,
                                  description="The integral's torque is kept within this "
                                              "fraction of m g l [-]")
    done_angle: float = Field(0.03, gt=0, le=0.5, description="Completion band on theta [rad]")
    done_rate: float = Field(0.1, gt=0, le=5, description="Completion band on theta rate [rad/s]")
    done_time: float = Field(0.3, ge=0, le=10, description="Time inside the band to finish [s]")
    timeout: float = Field(6.0, gt=0, le=120, description="Abort after this long [s]")
    overshoot_limit: float = Field(0.0524, gt=0, le=0.5,
                                   description="Overshoot past the target that aborts (3 deg) [rad]")
    friction_margin: float = Field(0.85, gt=0, le=1,
                                   description="Fraction of the friction cone the controller "
                                               "may use [-]; holding still at about 29 deg "
                                               "needs mu >= 0.62 (l/H = 0.69), so lying down "
                                               "needs friction x margin above that")
    floor_angle: float = Field(0.005, gt=0, le=0.1,
                               description="Lying down, theta this close to flat is on the "
                                           "floor: the touchdown rate is taken there and the "
                                           "lift is capped at the gravity hold, ramped to zero "
                                           "over done_time [rad]")
    brake_lag: float = Field(0.06, ge=0, le=1,
                             description="Overshoot braking counts on the rotors taking at "
                                         "least this long to reach the braking thrust (two "
                                         "nominal time constants: 60 ms; 0.12 s, for a lag 50 % "
                                         "longer and an ESC's reversal, braked the real-time "
                                         "stand-up back off the gimbals: the FC's attitude "
                                         "reaches the tick late too) [s]")
    floor_hold: float = Field(0.85, gt=0, le=1,
                              description="On the floor the lift starts from this fraction of "
                                          "the model's gravity hold (below 1: a true weight "
                                          "moment up to this much smaller is not tipped up "
                                          "again) [-]")
    release_lead: float = Field(0.06, ge=0, le=0.5,
                                description="Lying down, the support is dropped from the "
                                            "model when theta + theta' release_lead leaves "
                                            "the footprint window: the rotors' lag plus the "
                                            "attitude delay [s]")
    touchdown_rate_max: float = Field(0.5, gt=0, le=10,
                                      description="Allowed theta rate on reaching flat [rad/s]")
    normal_force_min: float = Field(0.1, ge=0, le=1,
                                    description="Smallest floor normal force the controller "
                                                "keeps, as a fraction of m g [-]")
    abort_error: float = Field(0.3, gt=0, le=1.6,
                               description="Tracking error on theta that aborts [rad]")
    abort_saturated_time: float = Field(0.4, gt=0, le=10,
                                        description="Thrust saturated this long with a growing "
                                                    "error aborts [s]")


class Flight(Model):
    """Flying: setpoints to the flight controller."""

    takeoff_altitude: float = Field(1.0, gt=0.1, le=100, description="Default take-off [m]")
    speed_max: float = Field(1.0, gt=0, le=20, description="Horizontal speed cap [m/s]")
    landed_altitude: float = Field(0.05, gt=0, le=1, description="On-ground threshold [m]")


class Controllers(Model):
    """All controllers."""

    mpc: Mpc = Mpc()
    paths: Paths = Paths()
    corridor: Corridor = Corridor()
    yaw: YawLoop = YawLoop()
    transition: Transition = Transition()
    flight: Flight = Flight()
