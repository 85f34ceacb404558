"""A frame read from a log: python-can's ``Message`` attributes (what the
frame router reads), plus the line it came from (None in a binary log);
and the SocketCAN error frame convention every reader follows."""

from __future__ import annotations

from typing import Any

#: the error flag of a SocketCAN CAN id (``linux/can.h``); the class bits
#: below it are kept as the error frame's id
CAN_ERR_FLAG = 0x20000000
CAN_ERR_MASK = 0x1FFFFFFF


class Frame:
    """One frame of a log. Slots, not ``can.Message``: a log of millions
    of frames builds one a frame, and this costs half as much."""

    __slots__ = ("timestamp", "arbitration_id", "is_extended_id", "data", "dlc", "channel", "line",
                 "is_error_frame", "is_remote_frame", "is_fd", "bitrate_switch", "error_state_indicator",
                 "is_rx")

    def __init__(self, timestamp: float, arbitration_id: int, is_extended_id: bool, data: bytes,
                 dlc: int, channel: Any, line: int | None, is_error_frame: bool = False,
                 is_remote_frame: bool = False, is_fd: bool = False, bitrate_switch: bool = False,
                 error_state_indicator: bool = False) -> None:
        self.timestamp = timestamp
        self.arbitration_id = arbitration_id
        self.is_extended_id = is_extended_id
        self.data = data
        self.dlc = dlc
        self.channel = channel
        self.line = line
        self.is_error_frame = is_error_frame
        self.is_remote_frame = is_remote_frame
        self.is_fd = is_fd
        self.bitrate_switch = bitrate_switch
        self.error_state_indicator = error_state_indicator
        self.is_rx = True

    def __repr__(self) -> str:
        kind = "error" if self.is_error_frame else "remote" if self.is_remote_frame else "data"
        return (f"Frame(line={self.line}, t={self.timestamp}, id=0x{self.arbitration_id:X}, {kind}, "
                f"data={bytes(self.data).hex()})")


def from_message(msg: Any, line: int) -> Frame:
    """A python-can Message as a Frame of ``line``."""
    return Frame(msg.timestamp, msg.arbitration_id, msg.is_extended_id, bytes(msg.data), msg.dlc,
                 msg.channel, line, msg.is_error_frame, msg.is_remote_frame, msg.is_fd,
                 msg.bitrate_switch, msg.error_state_indicator)


def as_error_frame(msg: Any) -> Any:
    """A frame whose id carries CAN_ERR_FLAG is an error frame, its class
    bits the id (python-can's readers take the id as it is, or drop the
    classes); other frames pass unchanged."""
    if msg.arbitration_id & CAN_ERR_FLAG:
        msg.is_error_frame = True
        msg.arbitration_id &= CAN_ERR_MASK
    return msg
