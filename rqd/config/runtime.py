"""Daemon runtime: loop rates, failsafe limits, logging, and the simulated world."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal

from pydantic import Field, field_validator, model_validator

from rqd.config.base import Model
from rqd.config.truth import Truth


class Loop(Model):
    """Control-loop rates."""

    rolling_rate: float = Field(50.0, gt=0, le=1000, description="Rolling MPC rate [Hz]")
    transition_rate: float = Field(200.0, gt=0, le=2000, description="Transition rate [Hz]")
    flight_rate: float = Field(20.0, gt=0, le=500, description="Flight setpoint rate [Hz]")
    stall_threshold: float = Field(0.02, gt=0, le=10,
                                   description="Lateness counted as a host stall [s]")


class Failsafe(Model):
    """Staleness limits and thresholds the failsafes use."""

    pose_timeout: float = Field(0.3, gt=0, le=10, description="Pose older than this is stale [s]")
    setpoint_timeout: float = Field(1.0, gt=0, le=60,
                                    description="A user setpoint stream older than this is stale [s]")
    tip_over_angle: float = Field(0.6, gt=0, le=3.2,
                                  description="Roll away from upright that is a tip-over [rad]")
    stall_time: float = Field(1.0, gt=0, le=60,
                              description="Rolling with high demand and no motion for this long "
                                          "is a stall [s]")
    stall_speed: float = Field(0.02, gt=0, le=10, description="Speed below which counts as stopped [m/s]")
    hold_then_land: float = Field(5.0, gt=0, le=600,
                                  description="Flying hold before landing on link loss [s]")
    stall_demand: float = Field(0.7, gt=0, le=1,
                                description="Wheel demand that counts as pushing hard (stall "
                                            "check), as a fraction of the servo's torque limit "
                                            "or of the MPC's acceleration bound [-]")
    stall_yaw_rate: float = Field(0.1, gt=0, le=10,
                                  description="Yaw rate above which the vehicle counts as moving "
                                              "(stall check) [rad/s]")
    battery_low_remaining: float = Field(0.25, ge=0, le=1,
                                         description="Remaining charge below this is low [-]")
    battery_critical_remaining: float = Field(0.1, ge=0, le=1,
                                              description="Remaining charge below this is "
                                                          "critical [-]")
    battery_delay: float = Field(2.0, ge=0, le=60,
                                 description="A battery condition must last this long (rides "
                                             "through voltage sag) [s]")
    flat_tolerance: float = Field(0.15, gt=0, le=0.8,
                                  description="|theta| within this is lying flat [rad]")
    upright_tolerance: float = Field(0.15, gt=0, le=0.8,
                                     description="|theta - pi/2| within this is upright [rad]")
    settle_timeout: float = Field(3.0, gt=0, le=60,
                                  description="A transition's settle phase must finish within "
                                              "this [s]")
    mpc_failures: int = Field(10, ge=1, le=10000,
                              description="Consecutive failed MPC solves that stop rolling [-]")
    collision_decel: float = Field(2.5, gt=0, le=1000,
                                   description="Rolling on the MPC's torque (which asks at most "
                                               "controllers.mpc.accel_max), a deceleration "
                                               "beyond this between two ticks is a collision "
                                               "[m/s^2]")
    collision_speed: float = Field(0.05, ge=0, le=10,
                                   description="Collisions are judged from this rolling speed "
                                               "up [m/s]")
    operator_required: bool = Field(False,
                                    description="Watch the operators' liveliness tokens "
                                                "(rqd/op/<name>/alive): with none alive for "
                                                "operator_timeout the operator_lost failsafe "
                                                "acts (rolling: stop; flying: hold, then land "
                                                "after hold_then_land; a transition finishes)")
    operator_timeout: float = Field(1.0, ge=0, le=600,
                                    description="No operator alive this long is operator loss "
                                                "(on top of Zenoh's lease, which is how long a "
                                                "cut link takes to drop a token) [s]")
    altitude_tolerance: float = Field(0.1, gt=0, le=10,
                                      description="Take-off is done within this of the target "
                                                  "altitude [m]")

    @model_validator(mode="after")
    def _battery(self) -> Failsafe:
        if self.battery_critical_remaining >= self.battery_low_remaining > 0:
            raise ValueError("battery_critical_remaining must be below battery_low_remaining")
        return self


class Logging(Model):
    """Flight log and console logging."""

    directory: Path = Field(Path("logs"), description="Where MCAP flight logs go")
    level: Literal["debug", "info", "warning", "error"] = "info"
    chunk_seconds: float = Field(0.5, gt=0, le=10,
                                 description="MCAP chunk length: at most this much is lost on a kill [s]")
    rotate_seconds: float = Field(900.0, ge=0, le=86400,
                                  description="A log running longer than this continues in a "
                                              "new file (X.001.mcap, X.002.mcap, ...), so the "
                                              "writer's index, kept for each file's footer, "
                                              "stays bounded on a long run; 0: never [s]")
    enabled: bool = True


class Foxglove(Model):
    """The live Foxglove view: a Foxglove WebSocket server (``foxglove.websocket.v1``) fed
    with the flight log's channels. The protocol has no authentication: on the vehicle it
    stays on loopback and users reach it through an SSH tunnel."""

    enabled: bool = Field(False, description="Serve the live view")
    listen: str = Field("127.0.0.1:8765", description="HOST:PORT the server binds (port 0: "
                                                      "any free one, announced in an event)")
    scene_rate: float = Field(10.0, gt=0, le=200,
                              description="/scene updates per second (the wheel, rotors, "
                                          "path, horizon, corridor, obstacles) [Hz]")
    backlog: int = Field(256, ge=16, le=65536,
                         description="Messages queued per client; a slow client loses the "
                                     "oldest, never delays the loop")

    @field_validator("listen")
    @classmethod
    def _listen(cls, v: str) -> str:
        host, sep, port = v.rpartition(":")
        if not sep or not host or not port.isdigit() or not 0 <= int(port) <= 65535:
            raise ValueError(f"listen must be HOST:PORT with a port 0..65535 (got {v!r})")
        return v

    @property
    def host(self) -> str:
        """The address to bind."""
        return self.listen.rpartition(":")[0].strip("[]")

    @property
    def port(self) -> int:
        """The port to bind (0: any)."""
        return int(self.listen.rpartition(":")[2])


class Sensors(Model):
    """Simulated sensors (fakes)."""

    mocap_rate: float = Field(100.0, gt=0, le=1000, description="Motion-capture rate [Hz]")
    mocap_position_noise: float = Field(0.001, ge=0, le=1, description="1-sigma [m]")
    mocap_angle_noise: float = Field(0.0087, ge=0, le=1, description="1-sigma [rad]")
    mocap_latency: float = Field(0.01, ge=0, le=1, description="Delay [s]")
    imu_rate: float = Field(200.0, gt=0, le=10000, description="IMU rate [Hz]")
    gyro_noise: float = Field(0.005, ge=0, le=1, description="1-sigma [rad/s]")
    attitude_noise: float = Field(0.002, ge=0, le=1, description="1-sigma [rad]")
    wheel_speed_noise: float = Field(0.01, ge=0, le=10, description="1-sigma [rad/s]")
    imu_latency: float = Field(0.002, ge=0, le=1, description="IMU delay [s]")
    accel_noise: float = Field(0.05, ge=0, le=10, description="Accelerometer 1-sigma [m/s^2]")
    wheel_speed_rate: float = Field(200.0, gt=0, le=10000, description="Wheel speed rate [Hz]")
    wheel_speed_latency: float = Field(0.002, ge=0, le=1, description="Wheel speed delay [s]")
    esc_rate: float = Field(50.0, gt=0, le=10000, description="ESC RPM telemetry rate [Hz]")
    esc_rpm_noise: float = Field(20.0, ge=0, le=10000, description="ESC RPM 1-sigma [rpm]")
    esc_latency: float = Field(0.01, ge=0, le=1, description="ESC telemetry delay [s]")
    battery_rate: float = Field(10.0, gt=0, le=1000, description="Battery monitor rate [Hz]")
    voltage_noise: float = Field(0.02, ge=0, le=10, description="Voltage 1-sigma [V]")
    current_noise: float = Field(0.1, ge=0, le=100, description="Current 1-sigma [A]")
    battery_latency: float = Field(0.0, ge=0, le=1, description="Battery monitor delay [s]")


class Sitl(Model):
    """ArduCopter SITL as the fakes' flight controller (``fakes.fc = "sitl"``), flying the
    plant over SITL's JSON physics interface (rqd.drivers.fake.sitl)."""

    binary: Path | None = Field(None, description="The ArduCopter SITL binary (None: the "
                                                  "RQD_SITL environment variable)")
    speedup: float = Field(1.0, gt=0, le=1000,
                           description="SITL's --speedup: at most this many times real time "
                                       "(lock-stepped; 1 when a daemon runs in real time) [-]")
    frame_rate: int = Field(1000, ge=800, le=10000,
                            description="Physics frames per second of simulated time "
                                        "(SIM_RATE_HZ), one lock-stepped round trip each: "
                                        "fewer keep SITL nearer real time on a loaded host; "
                                        "ArduCopter refuses to arm below 1.8 x its 400 Hz "
                                        "loop ('Arm: Gyro 0 rate ... < loop ratex1.8'); the "
                                        "plant steps at a multiple [Hz]")
    parameters: tuple[Path, ...] = Field(
        (), description="Parameter files given to SITL after the vehicle's and sitl.parm "
                        "(later files win)")
    esc_deadband: int = Field(0, ge=0, le=998,
                              description="ESC model: DShot steps at the bottom of each 3D "
                                          "band read as a stop [-]")
    esc_reversal_delay: float = Field(0.0, ge=0, le=10,
                                      description="ESC model: stop held before a 3D ESC "
                                                  "spins the other way [s]")
    start_timeout: float = Field(30.0, gt=0, le=300,
                                 description="Deadline on SITL's first physics frame [s]")
    workdir: Path | None = Field(None, description="SITL's working directory, kept (None: a "
                                                   "fresh temporary one, removed)")


class Fakes(Model):
    """Hardware-in-the-loop fakes and the plant behind them."""

    fc: Literal["fake", "sitl"] = Field(
        "fake", description="The flight controller of the fakes: rqd's fake ArduCopter, or "
                            "ArduCopter SITL flying the plant ([fakes.sitl]); with sitl, "
                            "fc_port is SITL's MAVLink TCP port")
    sitl: Sitl = Sitl()
    plant_rate: float = Field(1000.0, ge=500, le=20000, description="Plant integration rate [Hz]")
    fc_port: int = Field(14555, ge=0, le=65535,
                         description="UDP port the fake FC binds (0 = pick a free one)")
    servo_port: int = Field(29536, ge=0, le=65535,
                            description="socketcand port of the fake servo (0 = pick)")
    seed: int = Field(1, ge=0, description="Noise seed")
    dataflash_log: Path | None = Field(None, description="Where the fake FC writes its .bin log")
    sensors: Sensors = Sensors()
    truth: Truth = Field(Truth(), description="How the simulated vehicle differs from "
                                              "[vehicle] (the controllers never see it)")
    fc_params: dict[Annotated[str, Field(pattern=r"^[A-Z][A-Z0-9_]{0,15}$")], float] = Field(
        default_factory=dict,
        description="Fake FC parameter overrides by ArduPilot name, e.g. FS_GCS_ENABLE = 5 "
                    "(names and defaults: rqd.drivers.fake.fc.PARAMS)")
    home_lat: float = Field(47.397742, ge=-90, le=90,
                            description="Fake FC home latitude (fixed, no GPS) [deg]")
    home_lon: float = Field(8.545594, ge=-180, le=180,
                            description="Fake FC home longitude [deg]")
    home_alt: float = Field(488.0, ge=-500, le=9000,
                            description="Fake FC home altitude above mean sea level [m]")
