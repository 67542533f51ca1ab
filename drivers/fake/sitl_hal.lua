-- SITL only (drivers/fake/sitl.py): stands in for what ArduPilot's ChibiOS HAL does on the
-- vehicle and SITL's HAL does not: DShot outputs send 0 while disarmed. This script puts the
-- arming state on the output of function Script16 (sitl.parm: SERVO16_FUNCTION = 109),
-- 2000 us armed and 1000 us disarmed; the physics bridge's ESC model reads it.
local SCRIPT16 = 109
local PERIOD_MS = 2

local function update()
  SRV_Channels:set_output_pwm(SCRIPT16, arming:is_armed() and 2000 or 1000)
  return update, PERIOD_MS
end

gcs:send_text(6, "sitl_hal: arming state on Script16")
return update()
