"""ArduCopter SITL as the flight controller of the fakes, with rqd's plant as its physics.

:class:`SitlProcess` starts the ArduCopter SITL binary (``fakes.sitl.binary`` or the
``RQD_SITL`` environment variable) in a fresh temporary working directory with
``--model JSON:127.0.0.1``, free loopback ports for everything it opens and the project's
parameter files as ``--defaults``: the vehicle's ``drivers/ardupilot/rqd.parm`` (or, until
that file exists, the stand-in ``sitl-vehicle.parm`` beside this module) and then the
SITL-only ``sitl.parm`` (simulated sensors and battery, telemetry streams), then a per-run
file (frame rate). The rotor script ``drivers/ardupilot/rqd_rotors.lua`` and ``sitl_hal.lua``
(below) go into its ``scripts/``, with the MAVLink Lua modules found beside the binary.
SITL never outlives us: it runs in its own process group, gets SIGKILL when the thread
that started it dies (PR_SET_PDEATHSIG), and :meth:`SitlProcess.close` (also at exit)
kills the group.

:class:`JsonBridge` is the physics side of SITL's JSON interface, lock-stepped: for each
binary servo packet (magic 18458, 16 outputs in us; 29569 with 32) it runs the ESC model
(:mod:`rqd.drivers.fake.esc`) on the motor outputs, steps the plant by the frame's dt and
answers with one line of compact JSON (SITL's parser wants no spaces): timestamp [s],
``imu.gyro`` [rad/s] and ``imu.accel_body`` (specific force) [m/s^2] in body FRD,
``position`` [m] and ``velocity`` [m/s] in NED from the plant's origin, ``quaternion``
body FRD -> NED. The plant stays in rqd's frames (ENU, FLU): the conversion is
``rqd.controllers.frames``'.

What the vehicle's HAL does and SITL's does not: on DShot outputs ArduPilot's ChibiOS HAL
sends DShot 0 while disarmed. SITL's HAL has no DShot, so ``sitl_hal.lua`` puts the
arming state on output 16 (function Script16) and the ESC model zeroes the motors while
it reads disarmed (or before the script runs).

Motor order: ArduCopter numbers the motors of a QUAD frame by ``FRAME_TYPE``
(``libraries/AP_Motors/AP_MotorsMatrix.cpp``); the plant numbers them as the paper
(1 front left, 2 front right, 3 back right, 4 back left, spins ``vehicle.rotor.spin``).
:func:`motor_map` matches them by position and refuses a frame whose spin directions are not
the plant's (yaw control would run the wrong way).
"""

from __future__ import annotations

import atexit
import contextlib
import ctypes
import math
import os
import shutil
import signal
import socket
import struct
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterable, Mapping, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from rqd.config import Config
from rqd.config.vehicle import Vehicle
from rqd.controllers import mixer
from rqd.controllers.frames import qconj, quat_enu_flu_to_ned_frd, rotate
from rqd.drivers import pwm as pwm_rule
from rqd.drivers.fake.esc import Esc, EscSetup, dshot_value
from rqd.drivers.fake.plant import Plant

HERE = Path(__file__).resolve().parent
SITL_PARM = HERE / "sitl.parm"
"""SITL-only parameters: simulated sensors and battery, telemetry streams."""
STANDIN_VEHICLE_PARM = HERE / "sitl-vehicle.parm"
"""The vehicle's parameters until ``drivers/ardupilot/rqd.parm`` exists."""
HAL_SCRIPT = HERE / "sitl_hal.lua"
ARDUPILOT_DIR = HERE.parent / "ardupilot"
VEHICLE_PARM = ARDUPILOT_DIR / "rqd.parm"
ROTOR_SCRIPT = ARDUPILOT_DIR / "rqd_rotors.lua"
ENV_BINARY = "RQD_SITL"

MAGIC_16 = 18458
MAGIC_32 = 29569
_PKT_16 = struct.Struct("<HHI16H")
_PKT_32 = struct.Struct("<HHI32H")
SPARE_OFFSET = 2
"""SITL's SERIAL1 (``tcp:2``, a second MAVLink link) listens this far above SERIAL0."""
FRAME_RATE_MIN = 800
"""[Hz] SITL's IMU rate is its frame rate, and ArduCopter refuses to arm below 1.8 x its loop
rate (SCHED_LOOP_RATE 400): 'Arm: Gyro 0 rate 401Hz < loop ratex1.8 720Hz' (measured)."""
ARMED_OUTPUT = 16
"""Output (1-based) on which ``sitl_hal.lua`` reports the arming state: > 1500 us armed."""
MOTOR_FUNCTION_1 = 33
"""``SERVOn_FUNCTION`` of Motor1 (Motor k is 32 + k)."""
MOT_PWM_TYPE_DSHOT = (4, 5, 6, 7)
"""``MOT_PWM_TYPE`` values of DShot150/300/600/1200."""

# ArduCopter's QUAD motor tables (AP_MotorsMatrix::setup_quad_matrix): per FRAME_TYPE, for
# motors 1..4, (angle from the nose, clockwise positive [deg], spin seen from above: +1
# counter-clockwise (YAW_FACTOR_CCW), -1 clockwise).
QUAD_FRAMES: dict[int, tuple[str, tuple[tuple[float, int], ...]]] = {
    1: ("X", ((45.0, 1), (-135.0, 1), (-45.0, -1), (135.0, -1))),
    12: ("BF_X", ((135.0, -1), (45.0, 1), (-135.0, 1), (-45.0, -1))),
    18: ("BF_X_REV", ((135.0, 1), (45.0, -1), (-135.0, -1), (-45.0, 1))),
}
FRAME_CLASS_QUAD = 1
SCRIPTING_FRAME_CLASSES = {15: "Scripting Matrix", 16: "6DoF scripting"}
"""Frames whose motors a Lua script defines (AP_MotorsMatrix_Scripting_Dynamic,
AP_MotorsMatrix_6DoF_Scripting): the rotor script says which output drives which rotor."""
ROTOR_FUNCTION_PARAMS = ("RQD_FN1", "RQD_FN2", "RQD_FN3", "RQD_FN4")
"""The rotor script's output function of the paper's rotors 1..4 (drivers/ardupilot)."""


class SitlError(RuntimeError):
    """SITL could not be started or stopped talking; the message says why."""


# -- parameter files ---------------------------------------------------------------------------
def parse_parm(text: str, source: str = "<parm>") -> dict[str, float]:
    """``NAME VALUE`` lines of an ArduPilot parameter file (``#`` comments, blank lines, a
    comma or whitespace between name and value); a bad line raises naming file and line."""
    out: dict[str, float] = {}
    for n, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        parts = line.replace(",", " ").split()
        if len(parts) != 2:
            raise ValueError(f"{source}:{n}: expected NAME VALUE, got {raw.strip()!r}")
        name, val = parts
        if not name.replace("_", "").isalnum() or not name[0].isalpha() or len(name) > 16:
            raise ValueError(f"{source}:{n}: not a parameter name: {name!r}")
        try:
            out[name.upper()] = float(val)
        except ValueError:
            raise ValueError(f"{source}:{n}: {name}: not a number: {val!r}") from None
    return out


def load_parms(paths: Iterable[Path]) -> dict[str, float]:
    """The parameters of several files, later files overriding earlier ones (as SITL's
    ``--defaults a,b`` does)."""
    out: dict[str, float] = {}
    for p in paths:
        out.update(parse_parm(Path(p).read_text(), str(p)))
    return out


def vehicle_parm_files(extra: Sequence[Path] = ()) -> list[Path]:
    """The ``--defaults`` files in order: the vehicle's (or the stand-in), ``sitl.parm``,
    then ``extra``."""
    first = VEHICLE_PARM if VEHICLE_PARM.exists() else STANDIN_VEHICLE_PARM
    return [first, SITL_PARM, *extra]


SITL_ABSENT_PREFIXES = ("SERVO_BLH_",)
"""Vehicle parameters SITL's HAL does not have (it has no DShot): the ESC model reads them from
the files instead."""


def sync_params(port: int, want: Mapping[str, float], read: Iterable[str] = (),
                settle: float = 5.0, timeout: float = 30.0,
                sim_clock: Callable[[], float] = time.monotonic
                ) -> tuple[list[str], dict[str, float]]:
    """Make SITL's parameters the files' values over MAVLink (TCP ``port`` on loopback), and
    read ``read`` as well.

    SITL takes ``--defaults`` only for parameters that exist at boot; a script's own
    parameters (the rotor script's ``RQD_*``) appear later with the script's defaults, so
    they are set here once they appear (PARAM_SET; SITL keeps them in its eeprom). Waits up
    to ``settle`` [s] of ``sim_clock`` (SITL's simulated time) after the last answer for
    names still missing, ``timeout`` [s] of wall time in all. Returns the names SITL does not
    have (``SITL_ABSENT_PREFIXES`` are not asked for) and the values SITL reported.
    """
    from pymavlink import mavutil

    pending: dict[str, float | None] = {
        k: v for k, v in want.items() if not k.startswith(SITL_ABSENT_PREFIXES)}
    for name in read:
        pending.setdefault(name, None)
    values: dict[str, float] = {}
    # pymavlink reports connection retries on stdout, whose first line is rqd fakes' JSON
    with contextlib.redirect_stdout(sys.stderr):
        conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=250,
                                          source_component=190, retries=50)
    try:
        t0 = time.monotonic()
        asked = t0 - 1.0
        last_change = sim_clock()
        while pending:
            now = time.monotonic()
            if now - t0 > timeout or sim_clock() - last_change > settle:
                break
            if now - asked > 0.5:
                for name in pending:
                    conn.mav.param_request_read_send(1, 1, name.encode(), -1)
                asked = now
            m = conn.recv_match(type="PARAM_VALUE", blocking=True, timeout=0.1)
            if m is None:
                continue
            name = m.param_id if isinstance(m.param_id, str) else m.param_id.decode()
            name = name.rstrip("\x00")
            if name not in pending:
                continue
            last_change = sim_clock()
            got, v = float(m.param_value), pending[name]
            values[name] = got
            if v is None or math.isclose(got, v, rel_tol=1e-6, abs_tol=1e-6):
                del pending[name]
            else:
                conn.mav.param_set_send(1, 1, name.encode(), v,
                                        mavutil.mavlink.MAV_PARAM_TYPE_REAL32)
        return sorted(pending), values
    finally:
        conn.close()


# -- motor order -------------------------------------------------------------------------------
@dataclass(frozen=True)
class MotorOutput:
    """One motor: its output (0-based channel), ArduCopter motor number, plant rotor (0-based)."""

    channel: int
    motor: int
    rotor: int


def motor_map(vehicle: Vehicle, params: Mapping[str, float]) -> tuple[MotorOutput, ...]:
    """Which output drives which plant rotor, from ``FRAME_CLASS``/``FRAME_TYPE`` and
    ``SERVOn_FUNCTION`` (defaults: QUAD X, SERVO1..4 = Motor1..4).

    Raises ValueError naming the parameter when the frame is not a modelled QUAD, a motor
    has no output, or a motor's position or spin does not match a rotor of the plant.
    """
    fclass = int(params.get("FRAME_CLASS", FRAME_CLASS_QUAD))
    funcs = {ch: int(params.get(f"SERVO{ch + 1}_FUNCTION", MOTOR_FUNCTION_1 + ch if ch < 4
                                else 0)) for ch in range(16)}
    if fclass in SCRIPTING_FRAME_CLASSES:
        return _script_motor_map(fclass, params, funcs)
    if fclass != FRAME_CLASS_QUAD:
        raise ValueError(f"FRAME_CLASS = {fclass}: the plant is a quadrotor (FRAME_CLASS = 1, "
                         f"or a scripted frame: {sorted(SCRIPTING_FRAME_CLASSES)})")
    ftype = int(params.get("FRAME_TYPE", 1))
    if ftype not in QUAD_FRAMES:
        known = ", ".join(f"{k} ({v[0]})" for k, v in sorted(QUAD_FRAMES.items()))
        raise ValueError(f"FRAME_TYPE = {ftype}: not a modelled QUAD layout (known: {known})")
    name, motors = QUAD_FRAMES[ftype]
    pos = mixer.rotor_positions(vehicle)
    out: list[MotorOutput] = []
    for k, (angle, spin) in enumerate(motors, start=1):
        chans = [ch for ch, f in funcs.items() if f == MOTOR_FUNCTION_1 + k - 1]
        if not chans:
            raise ValueError(f"motor {k} has no output: no SERVOn_FUNCTION = "
                             f"{MOTOR_FUNCTION_1 + k - 1} (Motor{k})")
        a = math.radians(angle)
        fx, fy = math.cos(a), -math.sin(a)   # body FLU direction of the arm
        rotor = max(range(4), key=lambda i: fx * pos[i][0] + fy * pos[i][1])
        if fx * pos[rotor][0] + fy * pos[rotor][1] <= 0.0:
            raise ValueError(f"FRAME_TYPE = {ftype} ({name}): motor {k} at {angle:g} deg "
                             "matches no rotor of the plant")
        want = vehicle.rotor.spin[rotor]
        if spin != want:
            turn = {1: "counter-clockwise", -1: "clockwise"}
            raise ValueError(
                f"FRAME_TYPE = {ftype} ({name}) spins motor {k} (at {angle:g} deg) "
                f"{turn[spin]} but vehicle.rotor.spin makes rotor {rotor + 1} there "
                f"{turn[want]}: choose the FRAME_TYPE whose spins are the vehicle's "
                "(18, BF_X_REV, for spin = [1, -1, 1, -1])")
        out.extend(MotorOutput(ch, k, rotor) for ch in chans)
    rotors = sorted({m.rotor for m in out})
    if rotors != [0, 1, 2, 3]:
        raise ValueError(f"FRAME_TYPE = {ftype}: motors reach rotors {rotors}, not all four")
    return tuple(out)


def _script_motor_map(fclass: int, params: Mapping[str, float],
                      funcs: Mapping[int, int]) -> tuple[MotorOutput, ...]:
    """A scripted frame: the paper's rotor n is the output whose function is ``RQD_FNn``
    (the rotor script builds its motor matrix the same way)."""
    name = SCRIPTING_FRAME_CLASSES[fclass]
    missing = [p for p in ROTOR_FUNCTION_PARAMS if p not in params]
    if missing:
        raise ValueError(f"FRAME_CLASS = {fclass} ({name}): the rotor script's "
                         f"{', '.join(missing)} are not known (which output drives which "
                         "rotor)")
    out: list[MotorOutput] = []
    for rotor, pname in enumerate(ROTOR_FUNCTION_PARAMS):
        fn = int(params[pname])
        chans = [ch for ch, f in funcs.items() if f == fn]
        if not chans or not MOTOR_FUNCTION_1 <= fn < MOTOR_FUNCTION_1 + 12:
            raise ValueError(f"{pname} = {fn}: no motor output (SERVOn_FUNCTION = {fn}, "
                             f"Motor1..12 = {MOTOR_FUNCTION_1}..{MOTOR_FUNCTION_1 + 11})")
        out.extend(MotorOutput(ch, fn - MOTOR_FUNCTION_1 + 1, rotor) for ch in chans)
    if len({m.channel for m in out}) != len(out):
        raise ValueError("RQD_FN1..4 name one output for two rotors")
    return tuple(out)


def needs_script_params(params: Mapping[str, float]) -> bool:
    """A scripted frame whose rotor outputs (``RQD_FNn``) only SITL can tell."""
    return (int(params.get("FRAME_CLASS", FRAME_CLASS_QUAD)) in SCRIPTING_FRAME_CLASSES
            and any(p not in params for p in ROTOR_FUNCTION_PARAMS))


# -- ports and the process ---------------------------------------------------------------------
def _port_free(port: int, kind: int) -> bool:
    s = socket.socket(socket.AF_INET, kind)
    try:
        s.bind(("127.0.0.1", port))
        return True
    except OSError:
        return False
    finally:
        s.close()


def free_port(kind: int = socket.SOCK_STREAM) -> int:
    """A port free on loopback now (the OS's pick)."""
    s = socket.socket(socket.AF_INET, kind)
    try:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])
    finally:
        s.close()


def free_base_port(offsets: Sequence[int] = (0, 2, 3)) -> int:
    """A TCP port B with B + each offset free (SITL's ``tcp:N`` serial listens on B + N;
    SERIAL0, SERIAL1 and SERIAL2 at 0, 2, 3)."""
    for _ in range(200):
        b = free_port()
        if b + max(offsets) < 65536 and all(_port_free(b + o, socket.SOCK_STREAM)
                                            for o in offsets):
            return b
    raise SitlError("no free TCP port block for SITL's serial ports on 127.0.0.1")


def resolve_binary(configured: Path | None, env: Mapping[str, str] | None = None) -> Path:
    """The SITL binary: ``fakes.sitl.binary``, else ``$RQD_SITL``; a clear error naming both
    when neither is set or the file is not an executable."""
    env = os.environ if env is None else env
    if configured is not None:
        path, src = Path(configured), "fakes.sitl.binary"
    elif env.get(ENV_BINARY):
        path, src = Path(env[ENV_BINARY]), f"${ENV_BINARY}"
    else:
        raise SitlError(f"no ArduCopter SITL binary: set fakes.sitl.binary in the config or "
                        f"the {ENV_BINARY} environment variable (e.g. "
                        f"{ENV_BINARY}=../shared/sitl/arducopter)")
    if not path.is_file() or not os.access(path, os.X_OK):
        raise SitlError(f"{src} = {path}: not an executable file")
    return path.resolve()


_PR_SET_PDEATHSIG = 1
_prctl = getattr(ctypes.CDLL(None, use_errno=True), "prctl", None)
"""Linux's prctl, looked up here in the parent: the child only calls it (between fork and exec
nothing that may take a lock another thread held at the fork). None elsewhere: there SITL
is still killed on close and at exit, not on a SIGKILL of this process."""


def _die_with_parent() -> None:  # runs in the child between fork and exec
    if _prctl is not None:
        _prctl(_PR_SET_PDEATHSIG, int(signal.SIGKILL), 0, 0, 0)


WORKDIR_PREFIX = "rqd-sitl-"
OWNER_FILE = "rqd-owner.pid"


def remove_stale_workdirs(root: Path | None = None) -> list[Path]:
    """Remove temporary SITL directories whose owner process is gone (a SIGKILLed run cannot
    remove its own); returns what it removed."""
    root = Path(tempfile.gettempdir()) if root is None else root
    gone = []
    for d in root.glob(WORKDIR_PREFIX + "*"):
        try:
            pid = int((d / OWNER_FILE).read_text())
        except (OSError, ValueError):
            continue
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            shutil.rmtree(d, ignore_errors=True)
            gone.append(d)
        except PermissionError:
            continue
    return gone


@dataclass(frozen=True)
class SitlPorts:
    """Loopback ports of one SITL instance."""

    base: int
    """TCP: SERIAL0 (MAVLink) listens on ``base``, SERIAL1 (MAVLink) on ``base + 2``."""
    sim_in: int
    """UDP port SITL receives the physics' JSON on."""
    sim_out: int
    """UDP port of the physics (the bridge), where SITL sends its servo packets."""
    rc_in: int
    """UDP port of SITL's RC input (unused, kept off the defaults)."""
    irlock: int
    """UDP port of SITL's IR-LOCK simulator (unused, kept off its fixed default 9005)."""

    @property
    def mavlink(self) -> int:
        """TCP port of the MAVLink client link (SERIAL0)."""
        return self.base

    @property
    def mavlink_spare(self) -> int:
        """TCP port of a second MAVLink link (SERIAL1), e.g. a ground station."""
        return self.base + SPARE_OFFSET

    @property
    def params(self) -> int:
        """TCP port of the rig's own MAVLink link (SERIAL2), for the parameters."""
        return self.base + 3


@dataclass
class SitlProcess:
    """One ArduCopter SITL process in a fresh temporary directory (see the module doc)."""

    binary: Path
    parm_files: Sequence[Path]
    ports: SitlPorts
    home: tuple[float, float, float, float]
    """lat [deg], lon [deg], altitude AMSL [m], heading [deg]."""
    speedup: float = 1.0
    frame_rate: int = 1000
    scripts: Sequence[Path] = ()
    keep_dir: Path | None = None
    """Run in this directory instead of a temporary one (kept afterwards)."""
    workdir: Path = field(init=False)
    proc: subprocess.Popen[bytes] | None = field(init=False, default=None)
    _tmp: tempfile.TemporaryDirectory[str] | None = field(init=False, default=None)

    def __post_init__(self) -> None:
        if not (math.isfinite(self.speedup) and 0.0 < self.speedup <= 1000.0):
            raise ValueError(f"SITL speedup must be in (0, 1000], got {self.speedup}")
        if not FRAME_RATE_MIN <= self.frame_rate <= 10000:
            raise ValueError(f"SITL frame rate must be {FRAME_RATE_MIN}..10000 Hz (ArduCopter "
                             "refuses to arm when its gyro rate is below 1.8 x its 400 Hz "
                             f"loop), got {self.frame_rate}")
        for p in self.parm_files:
            if not Path(p).is_file():
                raise SitlError(f"SITL parameter file {p} does not exist")

    @property
    def log_path(self) -> Path:
        """SITL's own stdout and stderr."""
        return self.workdir / "sitl.log"

    def command(self) -> list[str]:
        """The SITL command line (run in :attr:`workdir`)."""
        lat, lon, alt, hdg = self.home
        p = self.ports
        return [str(self.binary), "--model", "JSON:127.0.0.1", "-I", "0",
                "--base-port", str(p.base), "--sim-port-in", str(p.sim_in),
                "--sim-port-out", str(p.sim_out), "--rc-in-port", str(p.rc_in),
                "--irlock-port", str(p.irlock),
                "--speedup", f"{self.speedup:g}", "--rate", str(self.frame_rate),
                "--home", f"{lat:.7f},{lon:.7f},{alt:.2f},{hdg:.1f}",
                "--defaults", ",".join(str(Path(f).resolve()) for f in
                                       [*self.parm_files, self.workdir / "run.parm"]),
                "--serial0", "tcp:0", "--serial1", "tcp:2", "--serial2", "tcp:3", "-w"]

    def start(self) -> None:
        """Lay out the working directory and start SITL (stdout/stderr to :attr:`log_path`).

        Call from a thread that lives as long as SITL should (PR_SET_PDEATHSIG fires when
        the starting thread ends)."""
        if self.keep_dir is not None:
            self.workdir = Path(self.keep_dir)
            self.workdir.mkdir(parents=True, exist_ok=True)
        else:
            remove_stale_workdirs()
            self._tmp = tempfile.TemporaryDirectory(prefix=WORKDIR_PREFIX)
            self.workdir = Path(self._tmp.name)
            (self.workdir / OWNER_FILE).write_text(str(os.getpid()))
        scripts = self.workdir / "scripts"
        scripts.mkdir(exist_ok=True)
        for s in self.scripts:
            shutil.copy(s, scripts / Path(s).name)
        modules = self.binary.parent / "scripts" / "modules"
        if self.scripts and modules.is_dir():
            shutil.copytree(modules, scripts / "modules", dirs_exist_ok=True)
        (self.workdir / "run.parm").write_text(
            "# written by rqd.drivers.fake.sitl for this run\n"
            f"SIM_RATE_HZ {self.frame_rate}\n")
        log = open(self.log_path, "wb")  # noqa: SIM115 - handed to the child, closed below
        try:
            self.proc = subprocess.Popen(
                self.command(), cwd=self.workdir, stdin=subprocess.DEVNULL, stdout=log,
                stderr=subprocess.STDOUT, start_new_session=True,
                preexec_fn=_die_with_parent)
        finally:
            log.close()
        atexit.register(self.close)

    def running(self) -> bool:
        """True while the process lives."""
        return self.proc is not None and self.proc.poll() is None

    def log_tail(self, lines: int = 12) -> str:
        """The end of SITL's output (for error messages)."""
        try:
            text = self.log_path.read_text(errors="replace")
        except (OSError, AttributeError):
            return ""
        return "\n".join(text.splitlines()[-lines:])

    def close(self) -> None:
        """Kill SITL's process group and remove the temporary directory (idempotent)."""
        proc, self.proc = self.proc, None
        if proc is not None:
            if proc.poll() is None:
                with contextlib.suppress(ProcessLookupError, PermissionError):
                    os.killpg(proc.pid, signal.SIGTERM)
                try:
                    proc.wait(2.0)
                except subprocess.TimeoutExpired:
                    with contextlib.suppress(ProcessLookupError, PermissionError):
                        os.killpg(proc.pid, signal.SIGKILL)
                    proc.wait(2.0)
            # anything it left in its group goes too
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(proc.pid, signal.SIGKILL)
        with contextlib.suppress(Exception):
            atexit.unregister(self.close)
        tmp, self._tmp = self._tmp, None
        if tmp is not None:
            tmp.cleanup()


# -- the JSON physics bridge -------------------------------------------------------------------
@dataclass(frozen=True)
class ServoFrame:
    """One servo packet of SITL: its frame rate [Hz], counter and outputs [us]."""

    frame_rate: int
    frame_count: int
    pwm: tuple[int, ...]


def decode_servo_packet(data: bytes) -> ServoFrame:
    """Decode SITL's binary servo packet (16 or 32 outputs); ValueError says what is wrong."""
    if len(data) == _PKT_16.size:
        magic, rate, count, *pwm = _PKT_16.unpack(data)
        want = MAGIC_16
    elif len(data) == _PKT_32.size:
        magic, rate, count, *pwm = _PKT_32.unpack(data)
        want = MAGIC_32
    else:
        raise ValueError(f"servo packet of {len(data)} bytes (expected {_PKT_16.size} or "
                         f"{_PKT_32.size})")
    if magic != want:
        raise ValueError(f"servo packet magic {magic} (expected {want} for {len(pwm)} "
                         "outputs)")
    if rate <= 0:
        raise ValueError(f"servo packet frame rate {rate} Hz")
    return ServoFrame(rate, count, tuple(pwm))


_JSON_LINE = ('{"timestamp":%.9f,"imu":{"gyro":[%.9g,%.9g,%.9g],"accel_body":[%.9g,%.9g,%.9g]},'
              '"position":[%.9g,%.9g,%.9g],"velocity":[%.9g,%.9g,%.9g],'
              '"quaternion":[%.9g,%.9g,%.9g,%.9g]}\n')


def physics_json(t: float, gyro_frd: Sequence[float], accel_frd: Sequence[float],
                 pos_ned: Sequence[float], vel_ned: Sequence[float],
                 quat_ned_frd: Sequence[float]) -> bytes:
    """One compact JSON line as SITL's JSON parser reads it (no spaces anywhere; 9
    significant digits: better than float32, which SITL parses most fields into)."""
    vals = (t, *gyro_frd, *accel_frd, *pos_ned, *vel_ned, *quat_ned_frd)
    if len(vals) != 17:
        raise ValueError(f"physics_json: expected 3+3+3+3+4 components, got {len(vals) - 1}")
    return (_JSON_LINE % vals).encode()


@dataclass(frozen=True)
class BridgeSetup:
    """What the bridge needs to know of the vehicle's outputs."""

    motors: tuple[MotorOutput, ...]
    esc: EscSetup
    dshot: bool
    """Motor outputs are DShot (``MOT_PWM_TYPE`` 4..7): the HAL zeroes them disarmed."""
    reversible_mask: int
    """``SERVO_BLH_3DMASK``: outputs (bit 0 = SERVO1) in DShot 3D mode."""

    @classmethod
    def from_params(cls, vehicle: Vehicle, params: Mapping[str, float], *,
                    deadband: int = 0, reversal_delay: float = 0.0) -> BridgeSetup:
        """From the vehicle config and the parameter files given to SITL."""
        pwm_type = int(params.get("MOT_PWM_TYPE", 0))
        return cls(motors=() if needs_script_params(params) else motor_map(vehicle, params),
                   esc=EscSetup(vehicle.dshot, deadband=deadband,
                                reversal_delay=reversal_delay),
                   dshot=pwm_type in MOT_PWM_TYPE_DSHOT,
                   reversible_mask=int(params.get("SERVO_BLH_3DMASK", 0)))


def pwm_dshot(setup: BridgeSetup, reversible: bool, pwm: int, armed: bool) -> int:
    """The DShot value an ESC reads for output width ``pwm`` [us] (0: stop).

    DShot outputs (``MOT_PWM_TYPE`` 4..7) through ArduPilot's HAL mapping; a PWM ESC reads
    1000..2000 us as throttle onto the same scale (no 3D, no disarmed zero)."""
    if setup.dshot:
        return dshot_value(pwm, reversible=reversible, armed=armed)
    return pwm_rule.dshot_value(pwm, reversible=False)


class JsonBridge:
    """SITL's physics: the plant behind the ESC model, one frame per servo packet.

    Runs in a thread of its own (:meth:`start`); ``lock`` is held while the plant steps
    (the fake servo and the sensors share it). ``error`` is a failure of the thread.
    """

    def __init__(self, plant: Plant, setup: BridgeSetup, *, port: int = 0,
                 recv_timeout: float = 0.5) -> None:
        self.plant = plant
        self.setup = setup
        self.lock = threading.RLock()
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(recv_timeout)
        self.port = int(self.sock.getsockname()[1])
        self.escs = [Esc(setup.esc, reversible=bool(setup.reversible_mask >> m.channel & 1))
                     for m in setup.motors]
        self.frames = 0
        """Frames answered (each stepped the plant once)."""
        self.resent = 0
        """Frames SITL sent again (no physics answer in time): answered without a step."""
        self.bad_packets = 0
        self.last_error = ""
        self.armed = False
        """The arming state the HAL model last read (``sitl_hal.lua`` on output 16)."""
        self.pwm: tuple[int, ...] = ()
        self.sim_t = plant.t
        self.error: BaseException | None = None
        self.first_frame = threading.Event()
        self._wall0: float | None = None
        self._sim0 = self.sim_t
        self.stalls = 0
        """Kept for the fakes' interface: lock-stepped, the plant never skips ahead."""
        self.last_stall = (0.0, 0.0)
        self.longest_stall = 0.0
        self._last_count: int | None = None
        self._last_reply = b""
        self._v_prev = tuple(plant.full_state()[3:6])
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def set_motors(self, motors: tuple[MotorOutput, ...]) -> None:
        """Which output drives which rotor (known late for a scripted frame: until then no
        rotor turns)."""
        with self.lock:
            self.setup = replace(self.setup, motors=motors)
            self.escs = [Esc(self.setup.esc,
                             reversible=bool(self.setup.reversible_mask >> m.channel & 1))
                         for m in motors]

    def handle(self, data: bytes) -> bytes | None:
        """One servo packet in, the JSON answer out (None: ignored, counted as bad)."""
        try:
            fr = decode_servo_packet(data)
        except ValueError as e:
            self.bad_packets += 1
            self.last_error = str(e)
            return None
        if self._last_count is not None and fr.frame_count == self._last_count:
            self.resent += 1           # SITL resends a frame it got no answer to
            return self._last_reply or None
        if self._last_count is not None and fr.frame_count < self._last_count:
            self.last_error = f"frame counter went back {self._last_count} -> " \
                              f"{fr.frame_count} (SITL restarted)"
        self._last_count = fr.frame_count
        dt = 1.0 / fr.frame_rate
        with self.lock:
            self._apply_outputs(fr.pwm)
            self.plant.step(dt)
            self.sim_t += dt
            reply = self._state(dt)
        self.frames += 1
        self._last_reply = reply
        return reply

    def _apply_outputs(self, pwm: tuple[int, ...]) -> None:
        self.pwm = pwm
        armed = len(pwm) >= ARMED_OUTPUT and pwm[ARMED_OUTPUT - 1] > 1500
        self.armed = armed
        w = [0.0, 0.0, 0.0, 0.0]
        t = self.sim_t
        for m, esc in zip(self.setup.motors, self.escs, strict=True):
            p = pwm[m.channel] if m.channel < len(pwm) else 0
            w[m.rotor] = esc.step(t, pwm_dshot(self.setup, esc.reversible, p, armed))
        self.plant.set_rotor_commands(np.array(w, dtype=np.float64))

    def _state(self, dt: float) -> bytes:
        st = self.plant.full_state()
        p, v = st[0:3], st[3:6]
        q = (st[6], st[7], st[8], st[9])
        g = self.plant.vehicle.gravity
        a = tuple((v[i] - self._v_prev[i]) / dt for i in range(3))
        self._v_prev = tuple(v)
        f_world = (a[0], a[1], a[2] + g)
        fb = rotate(qconj(q), f_world)            # specific force, body FLU
        return physics_json(
            self.sim_t, (st[10], -st[11], -st[12]), (fb[0], -fb[1], -fb[2]),
            (p[1], p[0], -p[2]), (v[1], v[0], -v[2]), quat_enu_flu_to_ned_frd(q))

    # -- the thread ----------------------------------------------------------------------
    def start(self) -> JsonBridge:
        """Serve SITL in a daemon thread."""
        self._stop.clear()
        self._thread = threading.Thread(target=self._run, name="sitl-bridge", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        try:
            while not self._stop.is_set():
                try:
                    data, addr = self.sock.recvfrom(512)
                except TimeoutError:
                    continue
                except OSError:
                    if self._stop.is_set():
                        return
                    raise
                reply = self.handle(data)
                if reply is not None:
                    self.sock.sendto(reply, addr)
                    if self._wall0 is None:
                        self._wall0, self._sim0 = time.monotonic(), self.sim_t
                    self.first_frame.set()
        except BaseException as e:  # surfaced to the owner through .error
            self.error = e

    def speed(self, now: float | None = None) -> tuple[float, float]:
        """(simulated seconds, wall seconds) since the first frame answered: lock-stepped,
        SITL's time is the plant's, and on a loaded host it runs slower than real time
        (while a daemon on the wall clock sees the vehicle in slow motion)."""
        if self._wall0 is None:
            return 0.0, 0.0
        wall = (time.monotonic() if now is None else now) - self._wall0
        return self.sim_t - self._sim0, wall

    def stop(self) -> None:
        """Stop the thread and close the socket."""
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None
        self.sock.close()


# -- SITL + bridge -------------------------------------------------------------------------------
@dataclass
class SitlFc:
    """SITL flying rqd's plant: the process, the bridge and the MAVLink endpoint.

    ``start`` returns once SITL and the bridge exchange frames (``start_timeout`` [s]).
    """

    plant: Plant
    binary: Path
    home: tuple[float, float, float, float]
    speedup: float = 1.0
    frame_rate: int = 1000
    parm_files: Sequence[Path] = field(default_factory=vehicle_parm_files)
    deadband: int = 0
    reversal_delay: float = 0.0
    start_timeout: float = 30.0
    keep_dir: Path | None = None
    base_port: int = 0
    """SITL's MAVLink TCP port (SERIAL0; SERIAL1 is 2 above it); 0: a free one."""
    process: SitlProcess = field(init=False)
    bridge: JsonBridge = field(init=False)
    params: dict[str, float] = field(init=False)
    params_unknown: list[str] = field(init=False, default_factory=list)
    """Names of the parameter files that this SITL does not have (after :meth:`start`)."""

    def __post_init__(self) -> None:
        try:
            self.params = load_parms(self.parm_files)
        except (OSError, ValueError) as e:
            raise SitlError(f"SITL parameter files: {e}") from None
        try:
            setup = BridgeSetup.from_params(self.plant.vehicle, self.params,
                                            deadband=self.deadband,
                                            reversal_delay=self.reversal_delay)
        except ValueError as e:
            names = ", ".join(str(p) for p in self.parm_files)
            raise SitlError(f"SITL parameters ({names}): {e}") from None
        scripts = [s for s in (ROTOR_SCRIPT, HAL_SCRIPT) if s.exists()]
        base = self.base_port or free_base_port()
        taken = [base + o for o in (0, 2, 3) if not _port_free(base + o, socket.SOCK_STREAM)]
        if taken:
            raise SitlError(f"SITL's MAVLink TCP ports {base}, {base + 2}, {base + 3}: "
                            f"{', '.join(map(str, taken))} taken on 127.0.0.1 (fakes.fc_port "
                            "is SITL's SERIAL0 port with fakes.fc = \"sitl\"; 0 picks one)")
        self.bridge = JsonBridge(self.plant, setup)
        ports = SitlPorts(base=base, sim_in=free_port(socket.SOCK_DGRAM),
                          sim_out=self.bridge.port, rc_in=free_port(socket.SOCK_DGRAM),
                          irlock=free_port(socket.SOCK_DGRAM))
        self.process = SitlProcess(self.binary, self.parm_files, ports, self.home,
                                   speedup=self.speedup, frame_rate=self.frame_rate,
                                   scripts=scripts, keep_dir=self.keep_dir)

    @classmethod
    def from_config(cls, cfg: Config, plant: Plant) -> SitlFc:
        """From ``[fakes]`` and ``[fakes.sitl]``; SitlError names what is missing."""
        f, s = cfg.fakes, cfg.fakes.sitl
        return cls(plant, resolve_binary(s.binary), (f.home_lat, f.home_lon, f.home_alt, 0.0),
                   speedup=s.speedup, frame_rate=s.frame_rate,
                   parm_files=vehicle_parm_files(s.parameters), deadband=s.esc_deadband,
                   reversal_delay=s.esc_reversal_delay, start_timeout=s.start_timeout,
                   keep_dir=s.workdir, base_port=f.fc_port)

    @property
    def lock(self) -> threading.RLock:
        """Held while the plant steps."""
        return self.bridge.lock

    @property
    def url(self) -> str:
        """What a MAVSDK client connects to (SITL's SERIAL0)."""
        return f"tcpout://127.0.0.1:{self.process.ports.mavlink}"

    @property
    def spare_url(self) -> str:
        """A second MAVLink link (SERIAL1), e.g. for a ground station."""
        return f"tcpout://127.0.0.1:{self.process.ports.mavlink_spare}"

    @property
    def error(self) -> BaseException | None:
        """The bridge thread's failure, or SITL's exit."""
        if self.bridge.error is not None:
            return self.bridge.error
        if self.process.proc is not None and self.process.proc.poll() is not None:
            return SitlError(f"SITL exited with {self.process.proc.returncode}: "
                             f"{self.process.log_tail()}")
        return None

    def start(self) -> SitlFc:
        """Start the bridge and SITL, wait for the lock-step to run (SitlError if not)."""
        self.bridge.start()
        self.process.start()
        deadline = time.monotonic() + self.start_timeout
        while not self.bridge.first_frame.wait(0.1):
            err = self.error
            if err is not None or time.monotonic() > deadline:
                self.close()
                raise SitlError(f"SITL did not start its JSON physics exchange within "
                                f"{self.start_timeout:g} s ({err or 'no servo packet'}); "
                                f"its output:\n{self.process.log_tail()}")
        try:
            self.params_unknown, got = sync_params(
                self.process.ports.params, self.params, read=ROTOR_FUNCTION_PARAMS,
                timeout=self.start_timeout, sim_clock=lambda: self.bridge.sim_t)
        except (OSError, ConnectionError) as e:
            self.close()
            raise SitlError(f"SITL's parameter link (TCP {self.process.ports.params}): "
                            f"{e}") from None
        if needs_script_params(self.params):
            try:
                self.bridge.set_motors(motor_map(self.plant.vehicle, {**got, **self.params}))
            except ValueError as e:
                self.close()
                raise SitlError(f"SITL's rotor outputs: {e}") from None
        self.params_unknown = [n for n in self.params_unknown if n in self.params]
        return self

    def close(self) -> None:
        """Stop SITL and the bridge (idempotent)."""
        self.process.close()
        self.bridge.stop()


def plant_rate(cfg: Config) -> float:
    """The plant's rate under SITL: the smallest multiple of ``fakes.sitl.frame_rate`` at or
    above ``fakes.plant_rate`` (and 1000 Hz), so that every frame is whole plant steps [Hz]."""
    fr = cfg.fakes.sitl.frame_rate
    return float(fr * math.ceil(max(cfg.fakes.plant_rate, 1000.0) / fr - 1e-9))


def ready_text(fc: SitlFc) -> dict[str, object]:
    """The SITL part of ``rqd fakes``' endpoint line."""
    proc = fc.process.proc
    return {"fc_spare": fc.spare_url, "sitl": {"pid": proc.pid if proc is not None else None,
                                               "workdir": str(fc.process.workdir),
                                               "params_unknown": fc.params_unknown,
                                               "speedup": fc.speedup,
                                               "frame_rate": fc.frame_rate}}


__all__ = ["BridgeSetup", "JsonBridge", "MotorOutput", "SitlError", "SitlFc", "SitlPorts",
           "SitlProcess", "decode_servo_packet", "load_parms", "motor_map",
           "parse_parm", "physics_json", "resolve_binary", "vehicle_parm_files"]
