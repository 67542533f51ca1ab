"""State-estimator tuning: the rolling EKF (mocap + wheel odometry + gyro) and the pivot-angle
filter for transitions (:mod:`rqd.controllers.estimator`)."""

from __future__ import annotations

from typing import Literal

from pydantic import Field, model_validator

from rqd.config.base import Model


class Theta(Model):
    """Pivot-angle filter: [theta, theta rate] from the FC's attitude and gyro (transitions)."""

    accel_psd: float = Field(400.0, gt=0, le=1e7,
                             description="PSD of the white angular acceleration driving the "
                                         "theta rate [rad^2/s^3]")
    angle_std: float = Field(0.005, gt=0, le=1,
                             description="1-sigma of theta taken from the FC attitude [rad]")
    rate_std: float = Field(0.01, gt=0, le=10,
                            description="1-sigma of theta rate taken from the gyro [rad/s]")
    gate: float = Field(13.8, gt=0, le=1e9,
                        description="Chi-square gate on the 2-dof innovation (13.8: p = 0.999) "
                                    "[-]")
    reject_streak: int = Field(10, ge=1, le=100000,
                               description="Consecutive gated samples after which the filter "
                                           "re-initialises from the measurement [-]")
    timeout: float = Field(0.1, gt=0, le=10,
                           description="Attitude older than this makes theta stale [s]")


class Estimator(Model):
    """Rolling-state EKF over [x, y, yaw, v, yaw rate, gyro bias] (ENU, SI units), and where
    rqd's pose comes from."""

    pose_source: Literal["fc", "mocap"] = Field(
        "fc", description="'fc': the flight controller's local position (its own EKF) in every "
                          "mode; 'mocap': motion capture on rqd/<vid>/mocap, fused with wheel "
                          "odometry and the gyro by this EKF while rolling, and forwarded to "
                          "the flight controller for its EKF (external navigation) in every "
                          "mode")
    forward_rate: float = Field(30.0, ge=0, le=500,
                                description="Mocap poses forwarded to the flight controller "
                                            "(VISION_POSITION_ESTIMATE) per second; 0: none "
                                            "[Hz]")
    upright_band: float = Field(0.5, gt=0, le=1.0,
                                description="The EKF runs and gives the pose while rolling with "
                                            "|theta - pi/2| below this; the flight "
                                            "controller's pose otherwise [rad]")

    # process model
    accel_psd: float = Field(0.1, gt=0, le=1e6,
                             description="PSD of the white longitudinal acceleration driving v "
                                         "[m^2/s^3]")
    yaw_accel_psd: float = Field(1.0, gt=0, le=1e6,
                                 description="PSD of the white yaw acceleration driving the yaw "
                                             "rate [rad^2/s^3]")
    bias_psd: float = Field(1e-6, gt=0, le=1,
                            description="PSD of the gyro-bias random walk [rad^2/s^3]")
    max_step: float = Field(0.02, gt=0, le=1,
                            description="Longest single prediction step; longer gaps are "
                                        "sub-stepped [s]")
    max_coast: float = Field(5.0, gt=0, le=3600,
                             description="Longest gap one prediction integrates; beyond it the "
                                         "mean is frozen (the estimate is stale long before) [s]")
    # measurements
    mocap_position_std: float = Field(0.001, gt=0, le=1,
                                      description="1-sigma of mocap x and y [m]")
    mocap_yaw_std: float = Field(0.0087, gt=0, le=1,
                                 description="1-sigma of mocap heading [rad]")
    odometry_std: float = Field(0.005, gt=0, le=10,
                                description="1-sigma of the wheel's ground speed w_w R_w, slip "
                                            "included [m/s]")
    gyro_std: float = Field(0.005, gt=0, le=10,
                            description="1-sigma of the vertical gyro rate [rad/s]")
    # gates
    gate_mocap: float = Field(16.3, gt=0, le=1e9,
                              description="Chi-square gate on the 3-dof mocap innovation "
                                          "(16.3: p = 0.999) [-]")
    gate_odometry: float = Field(10.8, gt=0, le=1e9,
                                 description="Chi-square gate, 1 dof (10.8: p = 0.999) [-]")
    gate_gyro: float = Field(10.8, gt=0, le=1e9,
                             description="Chi-square gate, 1 dof (10.8: p = 0.999) [-]")
    # initialisation
    init_speed_std: float = Field(0.5, gt=0, le=100,
                                  description="1-sigma of v when initialised from mocap [m/s]")
    init_yaw_rate_std: float = Field(1.0, gt=0, le=100,
                                     description="1-sigma of the yaw rate at initialisation "
                                                 "[rad/s]")
    init_bias_std: float = Field(0.05, gt=0, le=10,
                                 description="1-sigma of the gyro bias at initialisation "
                                             "[rad/s]")
    # delay and clocks
    delay_compensation: bool = Field(True,
                                     description="Fuse mocap at its capture time (buffer and "
                                                 "replay); False fuses it at arrival [-]")
    history: float = Field(0.25, gt=0, le=5,
                           description="Replay buffer length; older measurements are refused "
                                       "[s]")
    mocap_clock: Literal["synced", "unsynced"] = Field(
        "synced", description="'synced': the sender stamps on a clock synchronised with the "
                              "daemon's (same host, chrony, PTP), stamps are capture times; "
                              "'unsynced': an unknown offset, estimated as the windowed "
                              "minimum of arrival - stamp minus mocap_latency_nominal")
    mocap_latency_nominal: float = Field(0.01, ge=0, le=1,
                                         description="Fastest sender-to-daemon latency assumed "
                                                     "for an unsynced clock [s]")
    latency_min: float = Field(-0.002, ge=-1, le=1,
                               description="Smallest plausible arrival - capture time; below "
                                           "it a stamp is 'ahead' and refused [s]")
    latency_max: float = Field(0.2, gt=0, le=5,
                               description="Largest usable mocap latency; older samples are "
                                           "refused [s]")
    clock_window: float = Field(10.0, gt=0, le=3600,
                                description="Window of the running minimum of arrival - stamp "
                                            "(tracks clock drift) [s]")
    # health
    mocap_timeout: float = Field(2.0, gt=0, le=60,
                                 description="Mocap older than this: stale [s]")
    odometry_timeout: float = Field(0.5, gt=0, le=60,
                                    description="Wheel odometry older than this: stale [s]")
    gyro_timeout: float = Field(0.5, gt=0, le=60,
                                description="Gyro older than this: stale [s]")
    max_position_std: float = Field(0.03, gt=0, le=100,
                                    description="Position 1-sigma above this: stale [m]")
    max_yaw_std: float = Field(0.05, gt=0, le=4,
                               description="Yaw 1-sigma above this: stale [rad]")
    nis_window: int = Field(100, ge=2, le=100000,
                            description="Accepted updates over which the mean NIS is taken [-]")
    nis_diverged: float = Field(6.0, gt=1, le=1e6,
                                description="Mean mocap NIS per dof above this: diverged "
                                            "(a consistent filter gives 1) [-]")
    reject_streak: int = Field(50, ge=1, le=100000,
                               description="Consecutive gated mocap samples that re-initialise "
                                           "the pose from mocap; half as many report diverged "
                                           "(50: 0.25 s of gated 100 Hz mocap, as long as a "
                                           "pose may be stale) [-]")
    restart_samples: int = Field(10, ge=2, le=10000,
                                 description="After a divergence the filter, and the gate of "
                                             "the poses forwarded to the flight controller, "
                                             "restart only on this many mocap samples in a "
                                             "row from one consistent source, none on a lone "
                                             "outlier; a second consistent source of half as "
                                             "many (a mislabelled rigid body) blocks the "
                                             "restart [-]")
    restart_window: float = Field(0.3, gt=0, le=60,
                                  description="... within this long [s]")
    forward_gate_speed: float = Field(5.0, gt=0, le=100,
                                      description="A mocap pose is forwarded to the flight "
                                                  "controller only within this speed of the "
                                                  "last forwarded one (plus "
                                                  "forward_gate_margin) [m/s]")
    forward_gate_margin: float = Field(0.05, gt=0, le=10,
                                       description="Noise allowance of that gate [m]")
    forward_gate_timeout: float = Field(0.3, gt=0, le=60,
                                        description="No pose through the gate this long: "
                                                    "it restarts on a consistent run [s]")
    reset_hold: float = Field(0.5, ge=0, le=60,
                              description="Diverged is held this long after a re-initialisation "
                                          "[s]")
    # input sanity
    position_limit: float = Field(1000.0, gt=0, le=1e6,
                                  description="|x|, |y| above this are invalid input [m]")
    speed_limit: float = Field(20.0, gt=0, le=1000,
                               description="|v| above this is invalid input [m/s]")
    rate_limit: float = Field(50.0, gt=0, le=1000,
                              description="|yaw rate| above this is invalid input [rad/s]")
    theta: Theta = Theta()

    @model_validator(mode="after")
    def _latencies(self) -> Estimator:
        if not self.latency_min < self.latency_max:
            raise ValueError("latency_min must be below latency_max")
        if self.latency_max > self.history:
            raise ValueError("latency_max must not exceed history (the replay buffer)")
        if not self.latency_min <= self.mocap_latency_nominal <= self.latency_max:
            raise ValueError("mocap_latency_nominal must lie in [latency_min, latency_max]")
        return self
