"""drivers/ardupilot/rqd_rotors.lua run by Lua 5.3 (lupa) against a mock of ArduPilot's bindings.

The mock records what the script does with ``mavlink``, ``SRV_Channels``, ``param``, ``gcs``,
``arming`` and ``Motors_6DoF``; firmware parameters (``param:get``) default to the vehicle's
``drivers/ardupilot/rqd.parm``; ``MAVLink/mavlink_msgs`` is replaced by a module whose decode
returns the table the test queued (ArduPilot's own module does the byte decoding on the flight controller).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from lupa import lua53

from rqd.config import load_config
from rqd.config.vehicle import DShot
from rqd.drivers.rotors import pwm_from_actuator

ROOT = Path(__file__).resolve().parent.parent
SCRIPT = ROOT / "drivers" / "ardupilot" / "rqd_rotors.lua"

MOCK = r"""
mock = { rx = {}, tx = {}, pwm = {}, texts = {}, armed = true, params = {}, fw = {},
         channels = { [33] = 0, [34] = 1, [35] = 2, [36] = 3 },
         registered = {}, blocked = {}, init = nil, prefix = nil, motors = {},
         motors_init = nil, auth = nil }
package.preload["MAVLink/mavlink_msgs"] = function()
  local M = {}
  local ids = { COMMAND_LONG = 76, COMMAND_ACK = 77 }
  function M.get_msgid(name) return ids[name] end
  function M.decode(msg, map)
    if msg.corrupt then error("corrupt message") end
    if map[msg.msgid] == nil then return nil end
    return msg
  end
  function M.encode(name, t) return ids[name], t end
  return M
end
mavlink = {}
function mavlink:init(n, depth) mock.init = { n, depth } return true end
function mavlink:register_rx_msgid(id) mock.registered[#mock.registered + 1] = id return true end
function mavlink:block_command(c) mock.blocked[#mock.blocked + 1] = c return true end
function mavlink:receive_chan()
  local m = table.remove(mock.rx, 1)
  if m == nil then return nil end
  return m.msg, m.chan
end
function mavlink:send_chan(chan, id, payload)
  mock.tx[#mock.tx + 1] = { chan = chan, id = id, msg = payload }
  return true
end
SRV_Channels = {}
function SRV_Channels:find_channel(fn) return mock.channels[fn] end
function SRV_Channels:set_output_pwm_chan_timeout(ch, pwm, t)
  mock.pwm[#mock.pwm + 1] = { ch, pwm, t }
end
param = {}
function param:add_table(key, prefix, n) mock.prefix = prefix return true end
function param:add_param(key, idx, name, default)
  local full = mock.prefix .. name
  if mock.params[full] == nil then mock.params[full] = default end
  return true
end
function Parameter(name) return { get = function(self) return mock.params[name] end } end
function param:get(name) return mock.fw[name] end
Motors_6DoF = {}
function Motors_6DoF:add_motor(n, r, p, y, t, f, rt, rev, order)
  mock.motors[#mock.motors + 1] = { n, r, p, y, t, f, rt, rev, order }
end
function Motors_6DoF:init(n)
  mock.motors_init = n
  return #mock.motors == n
end
gcs = {}
function gcs:send_text(sev, text) mock.texts[#mock.texts + 1] = text end
arming = {}
function arming:is_armed() return mock.armed end
function arming:get_aux_auth_id() return 3 end
function arming:set_aux_auth_failed(id, text) mock.auth = text end
function arming:set_aux_auth_passed(id) mock.auth = "passed" end
"""

ACCEPTED, TEMP_REJECTED, DENIED, UNSUPPORTED, FAILED = 0, 1, 2, 3, 4
PARM = SCRIPT.parent / "rqd.parm"


def parm_file() -> dict[str, float]:
    """drivers/ardupilot/rqd.parm as {name: value} (comment lines skipped)."""
    out: dict[str, float] = {}
    for line in PARM.read_text().splitlines():
        if line.strip() and not line.lstrip().startswith("#"):
            name, value = line.split()[:2]
            out[name] = float(value)
    return out


def firmware_params(band: int = 0) -> dict[str, float]:
    """The FC's parameters with rqd.parm loaded (SERVOn_REVERSED as RQD_FWD_BAND needs)."""
    fw = {**parm_file(), **{f"SERVO{i}_REVERSED": float(band) for i in range(1, 5)}}
    return fw


class Script:
    """The script loaded into a fresh Lua state with the mock bindings."""

    def __init__(self, params: dict[str, float] | None = None,
                 fw: dict[str, float | None] | None = None) -> None:
        self.lua = lua53.LuaRuntime(unpack_returned_tuples=True)
        self.lua.execute(MOCK)
        self.mock: Any = self.lua.globals().mock
        for k, v in (params or {}).items():
            self.mock.params[k] = v
        band = int((params or {}).get("RQD_FWD_BAND", 0))
        for k, f in {**firmware_params(band), **(fw or {})}.items():
            self.mock.fw[k] = f
        chunk = self.lua.eval("load")(SCRIPT.read_text(), "@rqd_rotors.lua")
        assert chunk is not None, "script does not compile"
        self.update, self.period = chunk()

    def send(self, *values: float, command: int = 187, set_: float = 0.0, chan: int = 1,
             sysid: int = 245, compid: int = 191, **extra: Any) -> None:
        p = (list(values) + [0.0] * 6)[:6]
        fields = {"msgid": 76, "command": command, "sysid": sysid, "compid": compid,
                  "param5": p[4], "param6": p[5], "param7": set_, **extra}
        for i in range(4):
            if i < len(values):
                fields[f"param{i + 1}"] = values[i]
        self.mock.rx[len(self.mock.rx) + 1] = self.lua.table_from(
            {"msg": self.lua.table_from(fields), "chan": chan})

    def step(self) -> None:
        fn, period = self.update()
        assert period == self.period
        self.update = fn

    def acks(self) -> list[dict[str, Any]]:
        out = []
        for i in range(1, len(self.mock.tx) + 1):
            t = self.mock.tx[i]
            assert t.id == 77
            out.append({"chan": t.chan, **dict(t.msg)})
        return out

    def pwms(self) -> list[tuple[int, int, int]]:
        return [tuple(self.mock.pwm[i].values()) for i in range(1, len(self.mock.pwm) + 1)]

    def texts(self) -> list[str]:
        return [self.mock.texts[i] for i in range(1, len(self.mock.texts) + 1)]

    def clear(self) -> None:
        self.lua.execute("mock.tx = {}; mock.pwm = {}")


def test_startup_registers_command_long_and_blocks_187() -> None:
    s = Script()
    assert list(s.mock.registered.values()) == [76]
    assert list(s.mock.blocked.values()) == [187]
    # queue depth first, then the number of message ids (one depth-1 queue dropped commands)
    assert list(s.mock.init.values()) == [16, 1]
    assert s.period == 5
    assert s.texts() == ["rqd_rotors: ready"]
    assert s.mock.auth == "passed"
    s.step()  # nothing queued: nothing sent
    assert s.acks() == [] and s.pwms() == []


def test_defaults_equal_the_bundled_config() -> None:
    cfg = load_config(ROOT / "configs" / "jetson.toml")
    s = Script()
    band = {"low": 0, "high": 1}[cfg.vehicle.dshot.forward_band]
    assert s.mock.params["RQD_FWD_BAND"] == band
    assert s.mock.params["RQD_TIMEOUT"] == round(cfg.links.rotors.actuator_timeout * 1000)


def test_frame_is_the_vehicles_reversible_quad() -> None:
    """The 6DoF matrix: every motor reversible, roll/pitch from where the rotor sits (paper
    numbering: 1 front left, 2 front right, 3 back right, 4 back left), yaw from the spin
    direction in the config, as ArduCopter's quad X factors (+-0.5)."""
    cfg = load_config(ROOT / "configs" / "jetson.toml")
    s = Script()
    motors = [list(s.mock.motors[i].values()) for i in range(1, 5)]
    assert s.mock.motors_init == 4
    left, front = [1, -1, -1, 1], [1, 1, -1, -1]
    for i, (n, roll, pitch, yaw, thr, fwd, right, rev, order) in enumerate(motors):
        assert n == s.mock.params[f"RQD_FN{i + 1}"] - 33
        assert (roll, pitch) == (0.5 * left[i], 0.5 * front[i])
        assert yaw == 0.5 * cfg.vehicle.rotor.spin[i]  # +1: counter-clockwise
        assert (thr, fwd, right, rev, order) == (1.0, 0.0, 0.0, True, i + 1)
    assert sorted(n for n, *_ in motors) == [0, 1, 2, 3]


@pytest.mark.parametrize(("fw", "params", "why"), [
    ({"FRAME_CLASS": 1}, {}, "FRAME_CLASS 1, needs 16"),
    ({"MOT_PWM_TYPE": 0}, {}, "MOT_PWM_TYPE 0, needs DShot"),
    ({"SERVO_BLH_3DMASK": None}, {}, "no SERVO_BLH_3DMASK"),
    ({"SERVO_BLH_3DMASK": 7}, {}, "SERVO4 not in SERVO_BLH_3DMASK"),
    ({"SERVO2_REVERSED": 1}, {}, "SERVO2_REVERSED must be 0"),
    ({}, {"RQD_FN2": 70}, "no output for RQD_FN2"),
])
def test_refuses_to_run_unless_outputs_are_3d_dshot(fw: dict[str, float | None],
                                                    params: dict[str, float], why: str) -> None:
    s = Script(params, fw)
    assert len(s.mock.motors) == 0  # the motors are never set up: ArduCopter will not arm
    assert s.mock.init is None and len(s.mock.registered) == 0
    assert s.texts()[0] == "rqd_rotors off: " + s.mock.auth.split(": ", 1)[1]
    assert why in s.texts()[0] and len(s.texts()[0]) <= 50  # one STATUSTEXT
    assert why in s.mock.auth  # arming refused with the reason (PreArm: ...)
    assert s.period == 10000
    s.send(0.5, 0.5, 0.5, 0.5)
    s.step()  # repeats the refusal, touches nothing, answers nothing (ArduPilot: UNSUPPORTED)
    assert s.pwms() == [] and s.acks() == [] and len(s.texts()) == 2


def test_without_the_mavlink_modules_the_frame_is_still_set_up() -> None:
    """The zero-thrust frame does not hang on the MAVLink modules: without them the motors
    are set up (the FC arms, flies, idles at zero thrust) and only rqd's commands are off."""
    lua = lua53.LuaRuntime(unpack_returned_tuples=True)
    lua.execute(MOCK)
    lua.execute('package.preload["MAVLink/mavlink_msgs"] = nil')
    mock: Any = lua.globals().mock
    for k, f in firmware_params().items():
        mock.fw[k] = f
    chunk = lua.eval("load")(SCRIPT.read_text(), "@rqd_rotors.lua")
    update, period = chunk()
    assert mock.motors_init == 4 and mock.auth == "passed"
    assert mock.init is None and period == 10000
    update()
    texts = [mock.texts[i] for i in range(1, len(mock.texts) + 1)]
    assert texts == ["rqd_rotors: no MAVLink modules: commands off"] * 2


def test_output_checks_skipped_only_in_sitl() -> None:
    no_dshot: dict[str, float | None] = {"MOT_PWM_TYPE": 0, "SERVO_BLH_3DMASK": None}
    assert Script(fw=no_dshot).mock.motors_init is None
    s = Script(fw={**no_dshot, "SIM_SPEEDUP": 1.0})  # SITL's own parameter
    assert s.mock.motors_init == 4
    assert s.texts() == ["rqd_rotors: SITL, output checks skipped", "rqd_rotors: ready"]


def test_values_map_to_pwm_with_timeout_and_are_acked_to_sender() -> None:
    s = Script({"RQD_FWD_BAND": 1})  # forward below 1500
    s.send(1.0, -1.0, 0.0, 0.5, chan=2, sysid=245, compid=191)
    s.step()
    # paper rotor 1..4 -> Motor3, Motor1, Motor4, Motor2 -> channels 2, 0, 3, 1 (0-based)
    assert s.pwms() == [(2, 1000, 250), (0, 2000, 250), (3, 1500, 250), (1, 1250, 250)]
    assert s.acks() == [{"chan": 2, "command": 187, "result": ACCEPTED, "progress": 0,
                         "result_param2": 0, "target_system": 245, "target_component": 191}]


def test_forward_band_low_puts_forward_above_1500() -> None:
    s = Script({"RQD_FWD_BAND": 0, "RQD_TIMEOUT": 400})
    s.send(1.0, -1.0, 0.002, -0.25)
    s.step()
    assert s.pwms() == [(2, 2000, 400), (0, 1000, 400), (3, 1501, 400), (1, 1375, 400)]


@settings(max_examples=150, deadline=None)
@given(values=st.lists(st.floats(-1.0, 1.0, allow_nan=False, width=32), min_size=4,
                       max_size=4),
       band=st.sampled_from(["low", "high"]))
def test_lua_mapping_equals_python_definition(values: list[float], band: str) -> None:
    s = _scripts[band]
    s.clear()
    s.send(*values)
    s.step()
    want = pwm_from_actuator(DShot(forward_band=band), np.float32(values)).tolist()
    got = {ch: pwm for ch, pwm, _ in s.pwms()}
    assert [got[2], got[0], got[3], got[1]] == want
    assert s.acks()[-1]["result"] == ACCEPTED


_scripts = {"low": Script({"RQD_FWD_BAND": 0}), "high": Script({"RQD_FWD_BAND": 1})}


def test_nan_leaves_that_rotor_alone() -> None:
    s = Script({"RQD_FWD_BAND": 1})
    s.send(math.nan, 0.2, math.nan, -0.2)
    s.step()
    assert [ch for ch, _, _ in s.pwms()] == [0, 1]
    assert s.acks()[0]["result"] == ACCEPTED


@pytest.mark.parametrize("bad", [1.5, -1.01, math.inf, -math.inf])
def test_out_of_range_is_denied_and_nothing_applied(bad: float) -> None:
    s = Script()
    s.send(0.1, 0.1, bad, 0.1)
    s.step()
    assert s.pwms() == []
    assert s.acks()[0]["result"] == DENIED


def test_float32_rounding_of_one_is_accepted() -> None:
    s = Script()
    s.send(1.0000001, -1.0000001, 0.0, 0.0)
    s.step()
    assert s.acks()[0]["result"] == ACCEPTED
    assert sorted(p for _, p, _ in s.pwms()) == [1000, 1500, 1500, 2000]


def test_other_commands_are_left_to_ardupilot() -> None:
    s = Script()
    s.send(1.0, command=400)  # arm: ArduPilot answers, not the script
    s.send(command=22)
    s.step()
    assert s.acks() == [] and s.pwms() == []


def test_other_actuator_set_is_unsupported() -> None:
    s = Script()
    s.send(0.3, 0.3, 0.3, 0.3, set_=1.0)
    s.step()
    assert s.pwms() == []
    assert s.acks()[0]["result"] == UNSUPPORTED
    assert any("actuator set" in t for t in s.texts())


def test_disabled_script_is_unsupported() -> None:
    s = Script({"RQD_ENABLE": 0})
    s.send(0.3, 0.3, 0.3, 0.3)
    s.step()
    assert s.pwms() == [] and s.acks()[0]["result"] == UNSUPPORTED


def test_disarmed_refuses_spinning_but_accepts_stop() -> None:
    s = Script()
    s.mock.armed = False
    s.send(0.3, 0.0, 0.0, 0.0)
    s.send(0.0, 0.0, 0.0, 0.0)
    s.step()
    assert [a["result"] for a in s.acks()] == [TEMP_REJECTED, ACCEPTED]
    assert [p for _, p, _ in s.pwms()] == [1500] * 4


def test_missing_output_fails_with_a_warning() -> None:
    s = Script()
    s.lua.execute("mock.channels[36] = nil")  # rotor 3's Motor4 output gone after start-up
    s.send(0.1, 0.1, 0.1, 0.1)
    s.step()
    assert s.pwms() == [] and s.acks()[0]["result"] == FAILED
    assert any("no output for rotor 3" in t for t in s.texts())


@pytest.mark.parametrize(("param", "passed"), [(1, 10), (100, 100), (60000, 5000)])
def test_timeout_parameter_is_clamped(param: int, passed: int) -> None:
    s = Script({"RQD_TIMEOUT": param})
    s.send(0.1, 0.1, 0.1, 0.1)
    s.step()
    assert {t for _, _, t in s.pwms()} == {passed}


def test_malformed_and_corrupt_messages_do_not_kill_the_script() -> None:
    s = Script()
    s.send(0.1, 0.1, 0.1, corrupt=True)       # decode raises
    s.send(0.1, 0.1, 0.1)                     # param4 missing: not a number
    s.send(0.2, 0.2, 0.2, 0.2)
    s.step()
    results = [a["result"] for a in s.acks()]
    assert results == [DENIED, ACCEPTED]
    assert any("bad message" in t for t in s.texts())
    assert len(s.pwms()) == 4


def test_burst_is_drained_four_per_update() -> None:
    """At most four a run (more exceeded ArduPilot's instruction limit in SITL and stopped
    the script); 200 runs a second still drain 800 commands a second."""
    s = Script()
    for k in range(10):
        s.send(k / 10, 0.0, 0.0, 0.0)
    s.step()
    assert len(s.acks()) == 4
    s.step()
    s.step()
    assert len(s.acks()) == 10
