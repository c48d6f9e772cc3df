"""A SITL-style MAVLink autopilot around rtalloc's internal plant (``firmware-bridge sitl``).

It runs the 6-DOF plant in real time with the paper's attitude PID (eq 28) as its inner loop and
speaks enough MAVLink, in the dialect of either PX4 or ArduPilot Copter, for the bridge daemon,
MAVSDK (``offboard.set_attitude``) and MAVProxy to connect, arm, switch mode and fly it:

* HEARTBEAT at 1 Hz from sysid 1 / compid 1 with the flavor's mode encoding and the armed flag;
  ATTITUDE, ATTITUDE_QUATERNION, LOCAL_POSITION_NED, SYS_STATUS, EXTENDED_SYS_STATE,
  HOME_POSITION and ATTITUDE_TARGET at default rates, changed by SET_MESSAGE_INTERVAL (511);
  REQUEST_MESSAGE (512) for AUTOPILOT_VERSION, HOME_POSITION and every streamed message.
* COMMAND_LONG arm/disarm (400), DO_SET_MODE (176), takeoff (22), land (21), with COMMAND_ACK;
  SET_MODE; PARAM_REQUEST_LIST / PARAM_REQUEST_READ / PARAM_SET for its parameters.
* SET_ATTITUDE_TARGET (unit quaternion FRD->NED, optional body rates per type_mask, thrust 0..1)
  is followed only when armed and in the flavor's offboard mode (PX4 OFFBOARD; ArduPilot GUIDED
  or GUIDED_NOGPS). Thrust: PX4 and ArduPilot with GUID_OPTIONS bit 3 use the thrust model of
  :class:`~firmware_bridge.frames.ThrustModel` (linear through the published hover throttle);
  ArduPilot otherwise reads it as a climb rate (0.5 holds, 1.0 climbs at WPNAV_SPEED_UP, 0.0
  sinks at WPNAV_SPEED_DN). A non-unit quaternion (off by more than 1e-3) is rejected (counted)
  and the vehicle holds level.
* When targets stop: PX4 switches to AUTO.LAND after COM_OF_LOSS_T (1 s); ArduPilot levels roll
  and pitch, keeps yaw and holds climb rate 0 after GUID_TIMEOUT (3 s), staying in its mode.
* PX4 accepts OFFBOARD only while setpoints are streaming (the last one less than 0.5 s old).

Several links can be open at once; telemetry goes to all, replies to the asking link. The
vehicle starts landed and disarmed at the home position; ground contact as in the plant.
Internal position hold (AUTO.LOITER, GUIDED without targets, take-off, land) uses rtalloc's
position PID and the saturated closed form.
"""

from firmware_bridge.sitl.peer import SitlConfig, SitlPeer

__all__ = ["SitlConfig", "SitlPeer"]
