--[[
rqd_rotors.lua: the Roller-Quadrotor's motors on ArduCopter (rqd, drivers/ardupilot/INSTALL.md).

1. The frame. With FRAME_CLASS = 16 (6DoF scripting) this script defines the four motors as
   reversible (Motors_6DoF:add_motor; the matrix is the vehicle's geometry and spin directions,
   configs/roller-quadrotor.toml). ArduCopter's mixer then writes zero thrust, i.e. the trim
   of 1500 us, whenever it is shut down (disarmed) or at ground idle, and positive thrust above
   1500 us in flight: on SERVO_BLH_3DMASK outputs 1500 us is DShot 3D stop, so nothing spins
   disarmed, and an override that times out returns the output to the mixer's zero thrust.
2. Per-rotor commands. ArduPilot has no handler for MAV_CMD_DO_SET_ACTUATOR (187). This
   script receives it from rqd (COMMAND_LONG, params 1..4 = rotors 1..4 in the paper's
   numbering, each in -1..1; NaN leaves that rotor alone; param7 = actuator set, RQD_SET),
   answers every one with a COMMAND_ACK to its sender, and sets each motor output with
   SRV_Channels:set_output_pwm_chan_timeout for RQD_TIMEOUT ms; after that the output is the
   mixer's again (zero thrust on the ground, see 1).
3. It refuses to run, saying why in a STATUSTEXT every RQD_WARN_S seconds and as an arming
   refusal ("PreArm: rqd_rotors: ..."), when the frame is not 6DoF scripting, the outputs are
   not DShot (MOT_PWM_TYPE 4..7) with every rotor in SERVO_BLH_3DMASK, or a rotor output's
   SERVOn_REVERSED disagrees with RQD_FWD_BAND. The motors are then never set up, and
   ArduCopter will not arm ("PreArm: Motors: Check frame class and type"). The output checks
   are skipped in SITL only (recognised by its SIM_SPEEDUP parameter), whose outputs are plain
   PWM that the simulated ESCs read as 3D.

Actuator value a -> PWM (the inverse of drivers/rotors.py, which defines it):
  a = 0 -> 1500 us (stop on a SERVO_BLH_3DMASK output),
  PWM = 1500 + s * floor(500 |a| + 0.5), where s = +1 if a's spin direction lies above
  1500 us: forward (a > 0) is above 1500 when RQD_FWD_BAND = 0 (the low DShot band
  48..1047 spins forward) and below when RQD_FWD_BAND = 1 (the high band 1048..2047; the
  motor outputs then need SERVOn_REVERSED = 1 so that the mixer's thrust is forward too).

Results: ACCEPTED (0); TEMPORARILY_REJECTED (1) for non-zero values while disarmed;
DENIED (2) for a value out of -1..1 or infinite (nothing applied); UNSUPPORTED (3) for
another actuator set or when RQD_ENABLE = 0; FAILED (4) when a motor output is not
configured. COMMAND_LONGs with other commands are left to ArduPilot (no ack from here).

Needs the MAVLink modules of ArduPilot's AP_Scripting (see INSTALL.md).
--]]

-- the frame (the safety) does not depend on these modules: without them the motors are still
-- set up, and only the per-rotor commands are off (ArduPilot then answers 187 UNSUPPORTED)
local have_msgs, mavlink_msgs = pcall(require, "MAVLink/mavlink_msgs")
if not have_msgs then
  mavlink_msgs = { get_msgid = function(_) return -1 end }
end

local COMMAND_LONG_ID = mavlink_msgs.get_msgid("COMMAND_LONG")
local msg_map = {}
msg_map[COMMAND_LONG_ID] = "COMMAND_LONG"

local MAV_CMD_DO_SET_ACTUATOR = 187
local RESULT_ACCEPTED = 0
local RESULT_TEMPORARILY_REJECTED = 1
local RESULT_DENIED = 2
local RESULT_UNSUPPORTED = 3
local RESULT_FAILED = 4

local MAV_SEVERITY_CRITICAL = 2
local MAV_SEVERITY_WARNING = 4
local MAV_SEVERITY_INFO = 6

local PWM_NEUTRAL = 1500
local PWM_SPAN = 500
local N_ROTORS = 4
local VALUE_TOLERANCE = 1e-6    -- float32 rounding of +-1
local TIMEOUT_MIN_MS = 10
local TIMEOUT_MAX_MS = 5000
local UPDATE_MS = 5             -- 200 Hz polling of the receive buffer
local MAX_MSGS_PER_UPDATE = 4
local RX_QUEUE = 16            -- receive queue depth (mavlink:init's first argument)
local REFUSED_TEXT_MS = 10000   -- how often a refusal to run is repeated
local FRAME_CLASS_6DOF = 16     -- ArduCopter FRAME_CLASS: 6DoF scripting
local MOTOR1_FUNCTION = 33      -- SERVOn_FUNCTION of Motor1 (Motor n = 32 + n)
local DSHOT_TYPES = { [4] = true, [5] = true, [6] = true, [7] = true }  -- MOT_PWM_TYPE

-- the vehicle (configs/roller-quadrotor.toml): paper rotors 1 front left, 2 front right,
-- 3 back right, 4 back left; rotors 1 and 3 spin counter-clockwise seen from above
-- (vehicle.rotor.spin = [1, -1, 1, -1]). Matrix factors as ArduCopter's quad X (+-0.5):
-- roll + on the left, pitch + at the front, yaw + for a counter-clockwise rotor.
local ROTOR_ROLL = { 0.5, -0.5, -0.5, 0.5 }
local ROTOR_PITCH = { 0.5, 0.5, -0.5, -0.5 }
local ROTOR_YAW = { 0.5, -0.5, 0.5, -0.5 }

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
local RQD_FWD_BAND = add_param("FWD_BAND", 3, 0)     -- 0 low, 1 high = vehicle.dshot.forward_band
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

-- start-up checks and the frame ----------------------------------------------------------
local function rotor_channels()
  local chans = {}
  for i = 1, N_ROTORS do
    local chan = SRV_Channels:find_channel(math.floor(RQD_FN[i]:get()))
    if chan == nil then
      return nil, string.format("no output for RQD_FN%d", i)
    end
    chans[i] = chan
  end
  return chans, nil
end

-- SITL has SIM_* parameters, a flight controller never
local function is_sitl()
  return param:get("SIM_SPEEDUP") ~= nil
end

-- why the script must not run (nil: it may)
local function refusal()
  local frame = param:get("FRAME_CLASS")
  if frame ~= FRAME_CLASS_6DOF then
    return string.format("FRAME_CLASS %s, needs %d", tostring(frame), FRAME_CLASS_6DOF)
  end
  local chans, why = rotor_channels()
  if chans == nil then
    return why
  end
  if is_sitl() then
    return nil
  end
  local pwm_type = param:get("MOT_PWM_TYPE")
  if pwm_type == nil or not DSHOT_TYPES[math.floor(pwm_type)] then
    return string.format("MOT_PWM_TYPE %s, needs DShot 4..7", tostring(pwm_type))
  end
  local mask = param:get("SERVO_BLH_3DMASK")
  if mask == nil then
    return "no SERVO_BLH_3DMASK (no DShot)"
  end
  mask = math.floor(mask)
  local want_rev = 0
  if RQD_FWD_BAND:get() ~= 0 then
    want_rev = 1
  end
  for i = 1, N_ROTORS do
    local bit = 1 << chans[i]
    if mask & bit == 0 then
      return string.format("SERVO%d not in SERVO_BLH_3DMASK", chans[i] + 1)
    end
    local name = string.format("SERVO%d_REVERSED", chans[i] + 1)
    local rev = param:get(name)
    if rev == nil or math.floor(rev) ~= want_rev then
      return string.format("%s must be %d", name, want_rev)
    end
  end
  return nil
end

-- define the reversible motors; nil on success, else why not
local function setup_frame()
  for i = 1, N_ROTORS do
    local motor = math.floor(RQD_FN[i]:get()) - MOTOR1_FUNCTION
    Motors_6DoF:add_motor(motor, ROTOR_ROLL[i], ROTOR_PITCH[i], ROTOR_YAW[i], 1.0, 0.0, 0.0,
                          true, i)
  end
  if not Motors_6DoF:init(N_ROTORS) then
    return "6DoF motors not set up (RQD_FNn: Motor1..4)"
  end
  return nil
end

local auth_id = nil
pcall(function() auth_id = arming:get_aux_auth_id() end)

local function refuse(why)
  local text = "rqd_rotors off: " .. why
  if auth_id ~= nil then
    arming:set_aux_auth_failed(auth_id, "rqd_rotors: " .. why)
  end
  local function repeat_text()
    gcs:send_text(MAV_SEVERITY_CRITICAL, text)
    return repeat_text, REFUSED_TEXT_MS
  end
  return repeat_text()
end

local why = refusal()
if why == nil then
  why = setup_frame()
end
if why ~= nil then
  return refuse(why)
end

if auth_id ~= nil then
  arming:set_aux_auth_passed(auth_id)
end
if not have_msgs then
  local function no_modules()
    gcs:send_text(MAV_SEVERITY_WARNING, "rqd_rotors: no MAVLink modules: commands off")
    return no_modules, REFUSED_TEXT_MS
  end
  return no_modules()
end

mavlink:init(RX_QUEUE, 1)
mavlink:register_rx_msgid(COMMAND_LONG_ID)
-- keep ArduPilot from answering 187 itself with UNSUPPORTED (binding from 4.5 on)
pcall(function() mavlink:block_command(MAV_CMD_DO_SET_ACTUATOR) end)
if is_sitl() then
  gcs:send_text(MAV_SEVERITY_WARNING, "rqd_rotors: SITL, output checks skipped")
end
gcs:send_text(MAV_SEVERITY_INFO, "rqd_rotors: ready")
return update()
