"""What a vehicle does with each message a ground station sends it.

`handle_message` routes one decoded message to the vehicle: COMMAND_LONG /
COMMAND_INT (answered with COMMAND_ACK to the link that asked), SET_MODE,
PARAM_*, REQUEST_DATA_STREAM, MISSION_SET_CURRENT, and the mission protocol
(`sitl.missions`). Messages addressed to another system or component are
ignored, as ArduPilot does.
"""

from __future__ import annotations

import logging
import math

from companion.mavlink import AUTOPILOT_COMPONENT, mavlink
from sitl import telemetry
from sitl.vehicle import Vehicle

log = logging.getLogger(__name__)

M = mavlink
MISSION_MESSAGES = frozenset({
    "MISSION_COUNT", "MISSION_ITEM_INT", "MISSION_ITEM", "MISSION_ACK", "MISSION_REQUEST_LIST",
    "MISSION_REQUEST_INT", "MISSION_REQUEST", "MISSION_CLEAR_ALL",
})


def handle_message(v: Vehicle, link: int, msg, now_s: float) -> None:
    """Apply one message from ``link`` to vehicle ``v``; ``now_s`` is the protocol (wall) clock."""
    kind = msg.get_type()
    if kind in MISSION_MESSAGES:
        if getattr(msg, "mission_type", M.MAV_MISSION_TYPE_MISSION) == M.MAV_MISSION_TYPE_FENCE:
            v.outbox.extend(v.fence.handle(link, msg, now_s).replies)  # the mission run goes on as it was
            return
        outcome = v.mission.handle(link, msg, now_s)
        v.outbox.extend(outcome.replies)
        if outcome.mission_changed:
            v.mission_changed()
        return
    handler = _HANDLERS.get(kind)
    if handler is not None and _addressed_to(v, msg):
        handler(v, link, msg)


def _addressed_to(v: Vehicle, msg) -> bool:
    target = getattr(msg, "target_system", 0)
    component = getattr(msg, "target_component", 0)
    return target in (0, v.id) and component in (0, AUTOPILOT_COMPONENT)


def _ack(v: Vehicle, link: int, msg, command: int, result: int) -> None:
    v.send(M.MAVLink_command_ack_message(command, result, 0, 0, msg.get_srcSystem(), msg.get_srcComponent()), link)


# --------------------------------------------------------------------------
# Commands
# --------------------------------------------------------------------------


def _on_command_long(v: Vehicle, link: int, msg) -> None:
    _command(v, link, msg, (msg.param1, msg.param2, msg.param3, msg.param4, msg.param5, msg.param6, msg.param7))


def _on_command_int(v: Vehicle, link: int, msg) -> None:
    _command(v, link, msg, (msg.param1, msg.param2, msg.param3, msg.param4, msg.x, msg.y, msg.z))


def _command(v: Vehicle, link: int, msg, params: tuple) -> None:
    run = _COMMANDS.get(msg.command)
    if run is None:
        log.debug("fish %d: unsupported command %d", v.id, msg.command)
        _ack(v, link, msg, msg.command, M.MAV_RESULT_UNSUPPORTED)
        return
    if not _params_ok(msg.command, params):
        log.info("fish %d: %d denied: parameters %s out of range", v.id, msg.command, params)
        _ack(v, link, msg, msg.command, M.MAV_RESULT_DENIED)
        return
    result, then_send = run(v, params)
    _ack(v, link, msg, msg.command, result)
    if then_send is not None:
        v.send(then_send, link)


_PARAMS_USED = {  # command -> indices of the parameters it reads (the others may be anything, NaN included)
    M.MAV_CMD_COMPONENT_ARM_DISARM: (0,),
    M.MAV_CMD_DO_SET_MODE: (0, 1),
    M.MAV_CMD_MISSION_START: (0,),
    M.MAV_CMD_DO_SET_MISSION_CURRENT: (0,),
    M.MAV_CMD_DO_CHANGE_SPEED: (1,),
    M.MAV_CMD_SET_MESSAGE_INTERVAL: (0, 1),
    M.MAV_CMD_GET_MESSAGE_INTERVAL: (0,),
    M.MAV_CMD_REQUEST_MESSAGE: (0,),
}
MAX_PARAM = 2.0**31  # no parameter read here is an id, mode, speed or interval (us) beyond int32


def _params_ok(command: int, params: tuple) -> bool:
    """Whether the parameters a command reads are finite and fit an int32 (ids, modes, speeds, intervals).

    >>> _params_ok(M.MAV_CMD_DO_CHANGE_SPEED, (float("nan"), 1.0, 0, 0, 0, 0, 0))
    True
    >>> _params_ok(M.MAV_CMD_DO_CHANGE_SPEED, (0, float("inf"), 0, 0, 0, 0, 0))
    False
    """
    return all(math.isfinite(params[i]) and abs(params[i]) < MAX_PARAM for i in _PARAMS_USED.get(command, ()))


def _cmd_arm(v: Vehicle, p: tuple):
    return v.arm(p[0] >= 0.5), None


def _cmd_set_mode(v: Vehicle, p: tuple):
    if not int(p[0]) & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        return M.MAV_RESULT_UNSUPPORTED, None
    return v.set_mode(int(p[1])), None


def _cmd_mission_start(v: Vehicle, p: tuple):
    first = int(p[0])
    return v.start_mission(first if first > 0 else None), None


def _cmd_set_mission_current(v: Vehicle, p: tuple):
    return (M.MAV_RESULT_ACCEPTED if v.set_current(int(p[0])) else M.MAV_RESULT_DENIED), None


def _cmd_change_speed(v: Vehicle, p: tuple):
    if p[1] <= 0:
        return M.MAV_RESULT_DENIED, None
    v.guidance.cruise_mps = float(p[1])
    return M.MAV_RESULT_ACCEPTED, None


def _cmd_set_interval(v: Vehicle, p: tuple):
    ok = v.streams.set_interval(int(p[0]), p[1], v.t_s)
    return (M.MAV_RESULT_ACCEPTED if ok else M.MAV_RESULT_UNSUPPORTED), None


def _cmd_get_interval(v: Vehicle, p: tuple):
    msg_id = int(p[0])
    if not 0 <= msg_id <= 0xFFFF:  # MESSAGE_INTERVAL.message_id is a uint16
        return M.MAV_RESULT_DENIED, None
    return M.MAV_RESULT_ACCEPTED, M.MAVLink_message_interval_message(msg_id, v.streams.interval_us(msg_id))


def _cmd_request_message(v: Vehicle, p: tuple):
    return _send_once(v, int(p[0]))


def _send_once(v: Vehicle, msg_id: int):
    if not telemetry.can_build(msg_id):
        return M.MAV_RESULT_UNSUPPORTED, None
    msg = telemetry.build(v, msg_id) if msg_id != M.MAVLINK_MSG_ID_OBSTACLE_DISTANCE else None
    return (M.MAV_RESULT_FAILED, None) if msg is None else (M.MAV_RESULT_ACCEPTED, msg)


_COMMANDS = {
    M.MAV_CMD_COMPONENT_ARM_DISARM: _cmd_arm,
    M.MAV_CMD_DO_SET_MODE: _cmd_set_mode,
    M.MAV_CMD_MISSION_START: _cmd_mission_start,
    M.MAV_CMD_DO_SET_MISSION_CURRENT: _cmd_set_mission_current,
    M.MAV_CMD_DO_CHANGE_SPEED: _cmd_change_speed,
    M.MAV_CMD_SET_MESSAGE_INTERVAL: _cmd_set_interval,
    M.MAV_CMD_GET_MESSAGE_INTERVAL: _cmd_get_interval,
    M.MAV_CMD_REQUEST_MESSAGE: _cmd_request_message,
    M.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES: lambda v, p: _send_once(v, M.MAVLINK_MSG_ID_AUTOPILOT_VERSION),
    M.MAV_CMD_GET_HOME_POSITION: lambda v, p: _send_once(v, M.MAVLINK_MSG_ID_HOME_POSITION),
}


# --------------------------------------------------------------------------
# Other messages
# --------------------------------------------------------------------------


def _on_set_mode(v: Vehicle, link: int, msg) -> None:
    """SET_MODE: ArduPilot acknowledges it with a COMMAND_ACK whose command is the message id, 11."""
    if msg.base_mode & M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED:
        result = v.set_mode(msg.custom_mode)
    else:
        result = M.MAV_RESULT_UNSUPPORTED
    _ack(v, link, msg, M.MAVLINK_MSG_ID_SET_MODE, result)


def _on_param_request_list(v: Vehicle, link: int, msg) -> None:
    for value in v.params.all():
        v.send(value, link)


def _on_param_request_read(v: Vehicle, link: int, msg) -> None:
    value = v.params.read(_param_name(msg.param_id), msg.param_index)
    if value is not None:
        v.send(value, link)


def _on_param_set(v: Vehicle, link: int, msg) -> None:
    value = v.params.set(_param_name(msg.param_id), msg.param_value)
    if value is not None:
        v.send(value)  # ArduPilot tells every link about a changed parameter


def _param_name(param_id) -> str:
    if isinstance(param_id, bytes):
        param_id = param_id.decode("ascii", "replace")
    return param_id.rstrip("\x00")


def _on_request_data_stream(v: Vehicle, link: int, msg) -> None:
    v.streams.request_data_stream(msg.req_stream_id, msg.req_message_rate, bool(msg.start_stop), v.t_s)


def _on_mission_set_current(v: Vehicle, link: int, msg) -> None:
    v.set_current(msg.seq)


_HANDLERS = {
    "COMMAND_LONG": _on_command_long,
    "COMMAND_INT": _on_command_int,
    "SET_MODE": _on_set_mode,
    "PARAM_REQUEST_LIST": _on_param_request_list,
    "PARAM_REQUEST_READ": _on_param_request_read,
    "PARAM_SET": _on_param_set,
    "REQUEST_DATA_STREAM": _on_request_data_stream,
    "MISSION_SET_CURRENT": _on_mission_set_current,
}
