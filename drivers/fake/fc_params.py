"""The fake flight controller's parameters: ArduCopter 4.7's names, types and defaults
(``AP_Param``'s seam of the firmware), and the vehicle's parameter file reader.

Every name here exists in ArduCopter 4.7 (tests/test_sitl_fc.py checks against SITL); the
values are ArduCopter's defaults except the gains tuned for rqd's plant (see the docstrings)
and None (from the vehicle config). ``configs/sim.toml``'s ``fakes.fc_params`` sets what
``drivers/ardupilot/rqd.parm`` sets.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mav

R = mav

@dataclass(frozen=True)
class ParamSpec:
    """One parameter: default (None: from the config), MAV_PARAM_TYPE, meaning and units."""

    default: float | None
    ptype: int
    doc: str


_I8, _I16, _I32, _F = (R.MAV_PARAM_TYPE_INT8, R.MAV_PARAM_TYPE_INT16, R.MAV_PARAM_TYPE_INT32,
                       R.MAV_PARAM_TYPE_REAL32)

STREAM_GROUPS: dict[str, tuple[int, ...]] = {
    "MAV1_EXT_STAT": (R.MAVLINK_MSG_ID_SYS_STATUS, R.MAVLINK_MSG_ID_EXTENDED_SYS_STATE),
    "MAV1_POSITION": (R.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, R.MAVLINK_MSG_ID_LOCAL_POSITION_NED),
    "MAV1_EXTRA1": (R.MAVLINK_MSG_ID_ATTITUDE,),
    "MAV1_EXTRA3": (R.MAVLINK_MSG_ID_SYSTEM_TIME, R.MAVLINK_MSG_ID_BATTERY_STATUS,
                    R.MAVLINK_MSG_ID_ESC_TELEMETRY_1_TO_4),
}
"""ArduPilot's stream-rate groups [Hz] (4.7 names; 0 by default) and the messages of each
that this fake sends; applied at boot, as the firmware applies them."""

PARAMS: dict[str, ParamSpec] = {
    "MAV_SYSID": ParamSpec(1, _I16, "own system id (fixed at 1 here)"),
    "MAV_GCS_SYSID": ParamSpec(255, _I16, "GCS system id: its heartbeats and MANUAL_CONTROL"),
    **{g: ParamSpec(0, _I16, "stream rate group [Hz] (0: nothing unless asked)")
       for g in STREAM_GROUPS},
    "SCHED_LOOP_RATE": ParamSpec(400, _I16, "rate of the flight loops and motor outputs [Hz] "
                                            "(capped at the plant rate)"),
    "ARMING_CHECK": ParamSpec(1, _I32, "pre-arm checks: 0 off, else on"),
    "DISARM_DELAY": ParamSpec(10, _I8, "auto-disarm after landed [s] (0 off; ArduCopter's "
                                       "default 10: rqd.parm sets 0 so the vehicle can roll "
                                       "armed)"),
    "FRAME_CLASS": ParamSpec(1, _I8, "frame: 1 quad, 16 6DoF scripting (rqd.parm: the rotor "
                                     "script's reversible motors; the fake's mixer is that)"),
    "FS_GCS_ENABLE": ParamSpec(0, _I8, "GCS failsafe: 0 off, 1/2/3/6 RTL, 4/5 land, 7 brake "
                                       "then land"),
    "FS_GCS_TIMEOUT": ParamSpec(5.0, _F, "GCS heartbeat loss timeout [s]"),
    "BATT_CAPACITY": ParamSpec(None, _I32, "pack capacity [mAh]"),
    "BATT_LOW_VOLT": ParamSpec(None, _F, "low battery voltage [V] (0 off)"),
    "BATT_CRT_VOLT": ParamSpec(None, _F, "critical battery voltage [V] (0 off)"),
    "BATT_LOW_MAH": ParamSpec(0.0, _F, "low when remaining below this [mAh] (0 off)"),
    "BATT_CRT_MAH": ParamSpec(0.0, _F, "critical when remaining below this [mAh] (0 off)"),
    "BATT_LOW_TIMER": ParamSpec(10, _I8, "voltage below the limit this long triggers [s]"),
    "BATT_FS_LOW_ACT": ParamSpec(0, _I8, "low action: 0 warn, 1 land, 2/3/6 RTL, 4 land, "
                                         "5 disarm, 7 brake then land"),
    "BATT_FS_CRT_ACT": ParamSpec(0, _I8, "critical action (as BATT_FS_LOW_ACT)"),
    "BATT_ARM_VOLT": ParamSpec(0.0, _F, "minimum voltage to arm [V] (0 off)"),
    "GUID_TIMEOUT": ParamSpec(3.0, _F, "GUIDED velocity/acceleration target timeout [s]"),
    "SERVO_BLH_3DMASK": ParamSpec(15, _I32, "outputs in DShot 3D (reversible) mode, bitmask"),
    "SERVO_BLH_POLES": ParamSpec(14, _I8, "motor poles (ESC RawRPM = RPM * poles / 2)"),
    "MOT_PWM_TYPE": ParamSpec(6, _I8, "output protocol (6 DShot600)"),
    "MOT_SPIN_ARM": ParamSpec(0.0, _F, "throttle armed on the ground, 0..1 (0: stopped)"),
    "MOT_SPIN_MIN": ParamSpec(0.15, _F, "minimum throttle in flight, 0..1"),
    "MOT_YAW_HEADROOM": ParamSpec(200, _I16, "yaw's share of the output range that it may "
                                             "take from the collective [0..1000 = 0..1]"),
    "ANGLE_MAX": ParamSpec(3000, _I16, "maximum lean angle [cdeg]"),
    "ATC_INPUT_TC": ParamSpec(0.05, _F, "pilot/guided attitude input time constant [s] "
                                       "(ArduPilot default 0.15; crisper here)"),
    "ATC_RATE_R_MAX": ParamSpec(0.0, _F, "largest roll rate the attitude loop asks for "
                                         "[deg/s] (0: 344, i.e. 6 rad/s)"),
    "ATC_RATE_P_MAX": ParamSpec(0.0, _F, "largest pitch rate [deg/s] (0: 344)"),
    "ATC_RATE_Y_MAX": ParamSpec(0.0, _F, "largest yaw rate [deg/s] (0: 344)"),
    "ATC_ACCEL_R_MAX": ParamSpec(0.0, _F, "roll: far from the target the angle loop asks "
                                          "for no more rate than braking at this angular "
                                          "acceleration stops on it [cdeg/s^2] (0: P only)"),
    "ATC_ACCEL_P_MAX": ParamSpec(0.0, _F, "pitch: as ATC_ACCEL_R_MAX [cdeg/s^2]"),
    "ATC_ACCEL_Y_MAX": ParamSpec(0.0, _F, "yaw: as ATC_ACCEL_R_MAX [cdeg/s^2]"),
    "ATC_ANG_RLL_P": ParamSpec(12.0, _F, "roll angle P [1/s]"),
    "ATC_ANG_PIT_P": ParamSpec(12.0, _F, "pitch angle P [1/s]"),
    "ATC_ANG_YAW_P": ParamSpec(4.5, _F, "yaw angle P [1/s]"),
    "ATC_RAT_RLL_P": ParamSpec(30.0, _F, "roll rate P, angular acceleration per rate error "
                                         "[1/s] (unlike ArduPilot's normalised output)"),
    "ATC_RAT_RLL_I": ParamSpec(20.0, _F, "roll rate I [1/s^2]"),
    "ATC_RAT_RLL_D": ParamSpec(0.2, _F, "roll rate D [-]"),
    "ATC_RAT_PIT_P": ParamSpec(30.0, _F, "pitch rate P [1/s]"),
    "ATC_RAT_PIT_I": ParamSpec(20.0, _F, "pitch rate I [1/s^2]"),
    "ATC_RAT_PIT_D": ParamSpec(0.2, _F, "pitch rate D [-]"),
    "ATC_RAT_YAW_P": ParamSpec(8.0, _F, "yaw rate P [1/s]"),
    "ATC_RAT_YAW_I": ParamSpec(4.0, _F, "yaw rate I [1/s^2]"),
    "PSC_POSXY_P": ParamSpec(2.0, _F, "horizontal position P [1/s]"),
    "PSC_VELXY_P": ParamSpec(4.0, _F, "horizontal velocity P [1/s]"),
    "PSC_VELXY_I": ParamSpec(0.5, _F, "horizontal velocity I [1/s^2]"),
    "PSC_POSZ_P": ParamSpec(1.5, _F, "vertical position P [1/s]"),
    "PSC_VELZ_P": ParamSpec(6.0, _F, "vertical velocity P [1/s]"),
    "PSC_VELZ_I": ParamSpec(0.5, _F, "vertical velocity I [1/s^2]"),
    "WPNAV_SPEED": ParamSpec(500.0, _F, "horizontal speed limit [cm/s]"),
    "WPNAV_SPEED_UP": ParamSpec(250.0, _F, "climb speed limit [cm/s]"),
    "WPNAV_SPEED_DN": ParamSpec(150.0, _F, "descent speed limit [cm/s]"),
    "WPNAV_ACCEL": ParamSpec(250.0, _F, "horizontal acceleration limit [cm/s^2]"),
    "WPNAV_ACCEL_Z": ParamSpec(100.0, _F, "vertical acceleration limit [cm/s^2]"),
    "PILOT_SPEED_UP": ParamSpec(250.0, _F, "ALT_HOLD climb rate at full stick [cm/s]"),
    "PILOT_SPEED_DN": ParamSpec(150.0, _F, "ALT_HOLD descent rate at full stick [cm/s]"),
    "PILOT_Y_RATE": ParamSpec(202.5, _F, "yaw rate at full stick [deg/s]"),
    "LAND_SPEED": ParamSpec(50.0, _F, "final descent speed [cm/s]"),
    "RTL_ALT": ParamSpec(1500.0, _F, "RTL return altitude [cm]"),
    "VISO_TYPE": ParamSpec(0, _I8, "visual odometry / external pose: 0 none, 1 MAVLink "
                                   "(VISION_POSITION_ESTIMATE, ODOMETRY)"),
    "VISO_DELAY_MS": ParamSpec(10, _I16, "external pose latency [ms]"),
    "EK3_SRC1_POSXY": ParamSpec(3, _I8, "horizontal position source: 3 GPS (the plant here), "
                                        "6 external navigation"),
    "EK3_SRC1_POSZ": ParamSpec(1, _I8, "vertical position source: 1 baro (the plant here), "
                                       "6 external navigation"),
    "EK3_SRC1_YAW": ParamSpec(1, _I8, "yaw source: 1 compass, 6 external navigation (the "
                                      "fake's attitude is the plant's either way)"),
    "FS_CRASH_CHECK": ParamSpec(1, _I8, "crash check: 0 off, 1 disarm"),
    "FS_EKF_ACTION": ParamSpec(1, _I8, "EKF failsafe (position lost in a position mode): "
                                       "1 land, 3 land even in STABILIZE, 2 ALT_HOLD"),
}


VEHICLE_PARM = Path(__file__).resolve().parents[1] / "ardupilot" / "rqd.parm"
"""The vehicle's parameter file; ``configs/sim.toml``'s ``fakes.fc_params`` repeats the values
of the names this fake has (tests/test_fake_fc.py checks), as SITL gets it as --defaults."""
# ArduCopter's failsafe action numbers (no SmartRTL or mission here: those fall back to RTL/LAND)

def vehicle_parm(path: Path = VEHICLE_PARM) -> dict[str, float]:
    """A .parm file as {name: value}: ``NAME VALUE`` lines, ``#`` comment lines skipped."""
    out: dict[str, float] = {}
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        parts = line.replace(",", " ").split()
        try:
            out[parts[0]] = float(parts[1])
        except (IndexError, ValueError):
            raise ValueError(f"{path}:{n}: expected NAME VALUE, got {line!r}") from None
    return out


def _param_name(raw: bytes | str) -> str:
    if isinstance(raw, bytes):
        raw = raw.decode("ascii", errors="replace")
    return raw.split("\x00", 1)[0].strip()
