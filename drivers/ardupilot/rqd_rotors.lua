--[[
rqd_rotors.lua: per-rotor commands for the Roller-Quadrotor (rqd) on ArduPilot.

ArduPilot has no handler for MAV_CMD_DO_SET_ACTUATOR (187). This script receives it from
rqd (COMMAND_LONG, params 1..4 = rotors 1..4 in the paper's numbering, each in -1..1; NaN
leaves that rotor alone; param7 = actuator set, RQD_SET), answers every one with a
COMMAND_ACK to its sender, and drives each motor output with
SRV_Channels:set_output_pwm_chan_timeout, so that an output falls back by itself RQD_TIMEOUT
ms after the last command.

Actuator value a -> PWM (the inverse of drivers/rotors.py, which defines it):
  a = 0 -> 1500 us (stop on a SERVO_BLH_3DMASK output),
  PWM = 1500 + s * floor(500 |a| + 0.5), where s = +1 if a's spin direction lies above
  1500 us: forward (a > 0) is above 1500 when RQD_FWD_BAND = 0 (the low DShot band
  48..1047 spins forward) and below when RQD_FWD_BAND = 1 (the high band 1048..2047).

Results: ACCEPTED (0); TEMPORARILY_REJECTED (1) for non-zero values while disarmed;
DENIED (2) for a value out of -1..1 or infinite (nothing applied); UNSUPPORTED (3) for
another actuator set or when RQD_ENABLE = 0; FAILED (4) when a motor output is not
configured. COMMAND_LONGs with other commands are left to ArduPilot (no ack from here).

Needs the MAVLink modules of ArduPilot's AP_Scripting (see INSTALL.md).
--]]

local mavlink_msgs = require("MAVLink/mavlink_msgs")

local COMMAND_LONG_ID = mavlink_msgs.get_msgid("COMMAND_LONG")
local msg_map = {}
msg_map[COMMAND_LONG_ID] = "COMMAND_LONG"

local MAV_CMD_DO_SET_ACTUATOR = 187
local RESULT_ACCEPTED = 0
local RESULT_TEMPORARILY_REJECTED = 1
local RESULT_DENIED = 2
local RESULT_UNSUPPORTED = 3
local RESULT_FAILED = 4

local MAV_SEVERITY_WARNING = 4
local MAV_SEVERITY_INFO = 6

local PWM_NEUTRAL = 1500
local PWM_SPAN = 500
local N_ROTORS = 4
local VALUE_TOLERANCE = 1e-6    -- float32 rounding of +-1
local TIMEOUT_MIN_MS = 10
local TIMEOUT_MAX_MS = 5000
local UPDATE_MS = 5             -- 200 Hz polling of the receive buffer
local MAX_MSGS_PER_UPDATE = 8

-- parameters ----------------------------------------------------------------------------
local PARAM_TABLE_KEY = 87
local PARAM_TABLE_PREFIX = "RQD_"
assert(param:add_table(PARAM_TABLE_KEY, PARAM_TABLE_PREFIX, 8), "rqd_rotors: no param table")

local function add_param(name, idx, default)
  assert(param:add_param(PARAM_TABLE_KEY, idx, name, default),
         "rqd_rotors: could not add " .. PARAM_TABLE_PREFIX .. name)
  return Parameter(PARAM_TABLE_PREFIX .. name)
end

local RQD_ENABLE = add_param("ENABLE", 1, 1)
local RQD_TIMEOUT = add_param("TIMEOUT", 2, 250)     -- ms, = links.rotors.actuator_timeout
local RQD_FWD_BAND = add_param("FWD_BAND", 3, 1)     -- 0 low, 1 high = vehicle.dshot.forward_band
-- output function driving each rotor (paper numbering 1 FL, 2 FR, 3 BR, 4 BL); defaults are
-- ArduCopter Quad X motors: FL = Motor3 (35), FR = Motor1 (33), BR = Motor4 (36), BL = Motor2 (34)
local RQD_FN = {
  add_param("FN1", 4, 35),
  add_param("FN2", 5, 33),
  add_param("FN3", 6, 36),
  add_param("FN4", 7, 34),
}
local RQD_SET = add_param("SET", 8, 0)

-- MAVLink ---------------------------------------------------------------------------------
mavlink:init(1, 10)
mavlink:register_rx_msgid(COMMAND_LONG_ID)
-- keep ArduPilot from answering 187 itself with UNSUPPORTED (binding from 4.5 on)
pcall(function() mavlink:block_command(MAV_CMD_DO_SET_ACTUATOR) end)

local warned = {}
local function warn_once(key, text)
  if not warned[key] then
    warned[key] = true
    gcs:send_text(MAV_SEVERITY_WARNING, "rqd_rotors: " .. text)
  end
end

local function is_nan(x)
  return x ~= x
end

local function pwm_for(a, forward_side)
  local d = math.floor(math.abs(a) * PWM_SPAN + 0.5)
  if d > PWM_SPAN then
    d = PWM_SPAN
  end
  if d == 0 then
    return PWM_NEUTRAL
  end
  local side = forward_side
  if a < 0 then
    side = -forward_side
  end
  return PWM_NEUTRAL + side * d
end

local function timeout_ms()
  local t = math.floor(RQD_TIMEOUT:get())
  if t < TIMEOUT_MIN_MS then
    return TIMEOUT_MIN_MS
  elseif t > TIMEOUT_MAX_MS then
    return TIMEOUT_MAX_MS
  end
  return t
end

-- returns the MAV_RESULT for one DO_SET_ACTUATOR, applying it only when accepted
local function set_actuators(cmd)
  if RQD_ENABLE:get() == 0 then
    return RESULT_UNSUPPORTED
  end
  if cmd.param7 ~= RQD_SET:get() then
    warn_once("set", string.format("actuator set %s is not RQD_SET", tostring(cmd.param7)))
    return RESULT_UNSUPPORTED
  end
  local values = { cmd.param1, cmd.param2, cmd.param3, cmd.param4 }
  local moving = false
  for i = 1, N_ROTORS do
    local a = values[i]
    if type(a) ~= "number" then
      return RESULT_DENIED
    end
    if not is_nan(a) then
      if a > 1 + VALUE_TOLERANCE or a < -1 - VALUE_TOLERANCE then
        return RESULT_DENIED          -- also catches +-inf
      end
      if a ~= 0 then
        moving = true
      end
    end
  end
  local chans = {}
  for i = 1, N_ROTORS do
    if not is_nan(values[i]) then
      local chan = SRV_Channels:find_channel(math.floor(RQD_FN[i]:get()))
      if chan == nil then
        warn_once("fn" .. i, string.format("no output for rotor %d (RQD_FN%d)", i, i))
        return RESULT_FAILED
      end
      chans[i] = chan
    end
  end
  if moving and not arming:is_armed() then
    return RESULT_TEMPORARILY_REJECTED
  end
  local forward_side = 1
  if RQD_FWD_BAND:get() ~= 0 then
    forward_side = -1
  end
  local t = timeout_ms()
  for i = 1, N_ROTORS do
    if chans[i] ~= nil then
      SRV_Channels:set_output_pwm_chan_timeout(chans[i], pwm_for(values[i], forward_side), t)
    end
  end
  return RESULT_ACCEPTED
end

local function send_ack(chan, cmd, result)
  local ack = {
    command = cmd.command,
    result = result,
    progress = 0,
    result_param2 = 0,
    target_system = cmd.sysid,
    target_component = cmd.compid,
  }
  mavlink:send_chan(chan, mavlink_msgs.encode("COMMAND_ACK", ack))
end

local function handle(msg, chan)
  local cmd = mavlink_msgs.decode(msg, msg_map)
  if cmd == nil or cmd.msgid ~= COMMAND_LONG_ID then
    return
  end
  if cmd.command ~= MAV_CMD_DO_SET_ACTUATOR then
    return                            -- ArduPilot's own command: it answers
  end
  send_ack(chan, cmd, set_actuators(cmd))
end

local function update()
  for _ = 1, MAX_MSGS_PER_UPDATE do
    local msg, chan = mavlink:receive_chan()
    if msg == nil then
      break
    end
    local ok, err = pcall(handle, msg, chan)
    if not ok then
      warn_once("error", "bad message: " .. tostring(err))
    end
  end
  return update, UPDATE_MS
end

gcs:send_text(MAV_SEVERITY_INFO, "rqd_rotors: ready")
return update()
