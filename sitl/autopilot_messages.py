"""The autopilot stub's outgoing telemetry: one builder per message it streams or sends on
request, filled as ArduCopter fills it (GCS_Common.cpp, GCS_Mavlink.cpp) from the autopilot's
state. A builder returns None where ArduPilot sends nothing (no position before the EKF origin).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any, Final

from pymavlink.dialects.v20 import ardupilotmega as M

from homing.sitl.autopilot_modes import GUIDED_FLAG_MODES
from homing.sitl.autopilot_streams import DEFAULT_INTERVALS_S

if TYPE_CHECKING:
    from homing.sitl.autopilot import Autopilot, AutopilotConfig

TYPE_MASK_POSITION_TARGET: Final = 0x0FF8  # what ArduCopter reports: position only, no yaw
# ArduPilot's LOCATION_SCALING_FACTOR: metres per 1e-7 degree of latitude
LOCATION_SCALING_M_PER_E7: Final = 0.011131884502145034


def build(ap: Autopilot, msg_id: int) -> Any:
    """The message `msg_id` as the autopilot would send it now (None: nothing to send)."""
    builder = BUILDERS.get(msg_id)
    return builder(ap) if builder else None


def latlon_e7(config: AutopilotConfig, north_m: float, east_m: float) -> tuple[int, int]:
    """(lat, lon) in 1e-7 degrees of a point north/east of the origin, as ArduPilot's
    Location::offset does it (flat earth, LOCATION_SCALING_FACTOR)."""
    lat = config.origin_lat_deg * 1e7 + north_m / LOCATION_SCALING_M_PER_E7
    scale = max(math.cos(math.radians(config.origin_lat_deg)), 0.01)
    lon = config.origin_lon_deg * 1e7 + east_m / (LOCATION_SCALING_M_PER_E7 * scale)
    return int(round(lat)), int(round(lon))


def heartbeat(ap: Autopilot) -> Any:
    """ArduCopter's HEARTBEAT (GCS_Common.cpp send_heartbeat, GCS_Mavlink.cpp base_mode)."""
    base = M.MAV_MODE_FLAG_STABILIZE_ENABLED | M.MAV_MODE_FLAG_MANUAL_INPUT_ENABLED
    base |= M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
    if ap.mode in GUIDED_FLAG_MODES:
        base |= M.MAV_MODE_FLAG_GUIDED_ENABLED
    if ap.armed:
        base |= M.MAV_MODE_FLAG_SAFETY_ARMED
    status = M.MAV_STATE_ACTIVE if ap.vehicle.flying else M.MAV_STATE_STANDBY
    return M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_ARDUPILOTMEGA,
                                       base, ap.mode, status, 3)


def global_position(ap: Autopilot) -> Any:
    s = ap.vehicle.state()
    hdg = int(round(math.degrees(s.yaw_rad) * 100)) % 36000
    if not ap.origin_set:  # no location yet: ArduPilot sends zeros
        return M.MAVLink_global_position_int_message(ap.time_boot_ms, 0, 0, 0, 0, 0, 0, 0,
                                                     hdg)
    n, e, d = ap.estimate_ned()
    lat, lon = latlon_e7(ap.config, n, e)
    return M.MAVLink_global_position_int_message(
        ap.time_boot_ms, lat, lon, int(round((ap.config.origin_alt_m - d) * 1000)),
        int(round(-d * 1000)), int(round(s.vn_m_s * 100)), int(round(s.ve_m_s * 100)),
        int(round(s.vd_m_s * 100)), hdg)


def local_position(ap: Autopilot) -> Any:
    if not ap.origin_set:  # GCS_MAVLINK::send_local_position: nothing without origin
        return None
    s = ap.vehicle.state()
    n, e, d = ap.estimate_ned()
    return M.MAVLink_local_position_ned_message(ap.time_boot_ms, n, e, d, s.vn_m_s,
                                                s.ve_m_s, s.vd_m_s)


def attitude(ap: Autopilot) -> Any:
    s = ap.vehicle.state()
    return M.MAVLink_attitude_message(ap.time_boot_ms, s.roll_rad, s.pitch_rad, s.yaw_rad,
                                      0.0, 0.0, s.yaw_rate_rad_s)


def vfr_hud(ap: Autopilot) -> Any:
    s = ap.vehicle.state()
    speed = math.hypot(s.vn_m_s, s.ve_m_s)
    throttle = 0 if not ap.armed else (38 if s.flying else 10)
    heading = int(round(math.degrees(s.yaw_rad))) % 360
    return M.MAVLink_vfr_hud_message(speed, speed, heading, throttle,
                                     ap.config.origin_alt_m - s.down_m, -s.vd_m_s)


def sys_status(ap: Autopilot) -> Any:
    sensors = (M.MAV_SYS_STATUS_SENSOR_3D_GYRO | M.MAV_SYS_STATUS_SENSOR_3D_ACCEL
               | M.MAV_SYS_STATUS_SENSOR_3D_MAG | M.MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
               | M.MAV_SYS_STATUS_SENSOR_GPS | M.MAV_SYS_STATUS_AHRS
               | M.MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS)
    # the fence is there but off, as on a default ArduCopter (present, healthy, disabled)
    present = sensors | M.MAV_SYS_STATUS_GEOFENCE
    healthy = present if ap.origin_set else present & ~M.MAV_SYS_STATUS_SENSOR_GPS
    current_ca = 1500 if ap.vehicle.flying else (300 if ap.armed else 50)
    return M.MAVLink_sys_status_message(present, sensors, healthy, 150, 12600, current_ca,
                                        100, 0, 0, 0, 0, 0, 0)


def gps_raw(ap: Autopilot) -> Any:
    if not ap.origin_set:
        return M.MAVLink_gps_raw_int_message(int((ap.now_s - ap.boot_s) * 1e6), 1, 0, 0,
                                             0, 65535, 65535, 65535, 65535, 0)
    s = ap.vehicle.state()
    n, e, d = ap.estimate_ned()
    lat, lon = latlon_e7(ap.config, n, e)
    speed = math.hypot(s.vn_m_s, s.ve_m_s)
    cog = int(round(math.degrees(math.atan2(s.ve_m_s, s.vn_m_s)) * 100)) % 36000
    return M.MAVLink_gps_raw_int_message(
        int((ap.now_s - ap.boot_s) * 1e6), 3, lat, lon,
        int(round((ap.config.origin_alt_m - d) * 1000)), 121, 200,
        int(round(speed * 100)), cog if speed > 0.2 else 65535, 10)


def ekf_status(ap: Autopilot) -> Any:
    flags = (M.EKF_ATTITUDE | M.EKF_VELOCITY_HORIZ | M.EKF_VELOCITY_VERT
             | M.EKF_POS_VERT_ABS)
    if ap.origin_set:
        flags |= (M.EKF_POS_HORIZ_REL | M.EKF_POS_HORIZ_ABS | M.EKF_PRED_POS_HORIZ_REL
                  | M.EKF_PRED_POS_HORIZ_ABS)
    return M.MAVLink_ekf_status_report_message(flags, 0.05, 0.05, 0.05, 0.02, 0.0, 0.0)


def system_time(ap: Autopilot) -> Any:
    return M.MAVLink_system_time_message(int((ap.now_s + ap.unix_offset_s) * 1e6),
                                        ap.time_boot_ms)


def position_target(ap: Autopilot) -> Any:
    # GCS_MAVLINK_Copter::send_position_target_local_ned: GUIDED only; yaw not echoed (the
    # PX4 personality sends it the same way, in OFFBOARD)
    target = ap.guided_target
    if target is None:
        return None
    n, e, d = target
    return M.MAVLink_position_target_local_ned_message(
        ap.time_boot_ms, M.MAV_FRAME_LOCAL_NED, TYPE_MASK_POSITION_TARGET, n, e, d,
        0, 0, 0, 0, 0, 0, 0, 0)


def home_position(ap: Autopilot) -> Any:
    if not ap.origin_set:
        return None
    lat, lon = latlon_e7(ap.config, 0.0, 0.0)
    return M.MAVLink_home_position_message(
        lat, lon, int(round(ap.config.origin_alt_m * 1000)), 0, 0, 0, [1, 0, 0, 0],
        0, 0, 0, int((ap.now_s - ap.boot_s) * 1e6))


def gps_global_origin(ap: Autopilot) -> Any:
    if not ap.origin_set:
        return None
    lat, lon = latlon_e7(ap.config, 0.0, 0.0)
    return M.MAVLink_gps_global_origin_message(
        lat, lon, int(round(ap.config.origin_alt_m * 1000)),
        int((ap.now_s - ap.boot_s) * 1e6))


def autopilot_version(version: tuple[int, int, int]) -> Any:
    """AUTOPILOT_VERSION of a firmware `version` (major, minor, patch): the capabilities the
    stub serves, whichever autopilot it plays."""
    major, minor, patch = version
    caps = (M.MAV_PROTOCOL_CAPABILITY_MISSION_FLOAT | M.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
            | M.MAV_PROTOCOL_CAPABILITY_MISSION_INT | M.MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | M.MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            | M.MAV_PROTOCOL_CAPABILITY_MAVLINK2)
    flight_sw = (major << 24) | (minor << 16) | (patch << 8) | M.FIRMWARE_VERSION_TYPE_DEV
    return M.MAVLink_autopilot_version_message(caps, flight_sw, 0, 0, 0, [0] * 8, [0] * 8,
                                               [0] * 8, 0, 0, 0)


def extended_sys_state(ap: Autopilot) -> Any:
    # PX4 streams it (the landed state, MAV_LANDED_STATE) where ArduPilot's GCS does not ask
    if ap.vehicle.flying:
        landed = (M.MAV_LANDED_STATE_LANDING if ap.role == "land"
                  else M.MAV_LANDED_STATE_IN_AIR)
    else:
        landed = M.MAV_LANDED_STATE_ON_GROUND
    return M.MAVLink_extended_sys_state_message(M.MAV_VTOL_STATE_UNDEFINED, landed)


BUILDERS: Final[dict[int, Callable[[Autopilot], Any]]] = {
    # the heartbeat and the version are the personality's (ArduCopter's are above)
    M.MAVLINK_MSG_ID_HEARTBEAT: lambda ap: ap.personality.heartbeat(ap),
    M.MAVLINK_MSG_ID_SYS_STATUS: sys_status,
    M.MAVLINK_MSG_ID_GPS_RAW_INT: gps_raw,
    M.MAVLINK_MSG_ID_EKF_STATUS_REPORT: ekf_status,
    M.MAVLINK_MSG_ID_POSITION_TARGET_LOCAL_NED: position_target,
    M.MAVLINK_MSG_ID_ATTITUDE: attitude,
    M.MAVLINK_MSG_ID_GLOBAL_POSITION_INT: global_position,
    M.MAVLINK_MSG_ID_LOCAL_POSITION_NED: local_position,
    M.MAVLINK_MSG_ID_VFR_HUD: vfr_hud,
    M.MAVLINK_MSG_ID_SYSTEM_TIME: system_time,
    M.MAVLINK_MSG_ID_HOME_POSITION: home_position,
    M.MAVLINK_MSG_ID_GPS_GLOBAL_ORIGIN: gps_global_origin,
    M.MAVLINK_MSG_ID_AUTOPILOT_VERSION: lambda ap: ap.personality.autopilot_version(ap),
    M.MAVLINK_MSG_ID_EXTENDED_SYS_STATE: extended_sys_state,
}
assert set(DEFAULT_INTERVALS_S) <= set(BUILDERS)
