"""Daemon runtime: loop rates, failsafe limits, logging, and the simulated world."""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field

from rqd.config.base import Model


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


class Logging(Model):
    """Flight log and console logging."""

    directory: Path = Field(Path("logs"), description="Where MCAP flight logs go")
    level: Literal["debug", "info", "warning", "error"] = "info"
    chunk_seconds: float = Field(0.5, gt=0, le=10,
                                 description="MCAP chunk length: at most this much is lost on a kill [s]")
    enabled: bool = True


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


class Fakes(Model):
    """Hardware-in-the-loop fakes and the plant behind them."""

    plant_rate: float = Field(1000.0, ge=500, le=20000, description="Plant integration rate [Hz]")
    fc_port: int = Field(14555, ge=0, le=65535,
                         description="UDP port the fake FC binds (0 = pick a free one)")
    servo_port: int = Field(29536, ge=0, le=65535,
                            description="socketcand port of the fake servo (0 = pick)")
    seed: int = Field(1, ge=0, description="Noise seed")
    dataflash_log: Path | None = Field(None, description="Where the fake FC writes its .bin log")
    sensors: Sensors = Sensors()
