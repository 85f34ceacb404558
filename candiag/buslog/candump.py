"""candump's log format (``candump -l``, ``-L``), read line by line:

    (1436509052.249713) can0 123#11223344          classic CAN, 11-bit id
    (1436509052.249713) can0 12345678#R            remote frame, 29-bit id
    (1436509052.249713) can0 123#R5                remote frame, DLC 5
    (1436509052.249713) can0 123#1122334455667788_F  DLC 15 (len8_dlc)
    (1436509052.249713) can0 123##3112233          CAN FD, flags nibble 3
    (1436509052.249713) can0 20000040#0000000000000000  error frame (bus-off)

An error frame is told by CAN_ERR_FLAG in its id; its class bits and data
are kept. A trailing direction (``R``/``T``, as python-can writes) is
accepted. Anything else (CAN XL, a short line) raises ValueError with what
was expected.
"""

from __future__ import annotations

from .frame import CAN_ERR_FLAG, CAN_ERR_MASK, Frame

#: the data lengths of a CAN FD frame
FD_LENGTHS = frozenset((0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64))
_HEX = frozenset("0123456789abcdefABCDEF")
CANFD_BRS = 0x01
CANFD_ESI = 0x02


def parse_line(text: str, line: int) -> Frame | None:
    """The frame of one line; None for a blank line."""
    parts = text.split()
    if len(parts) != 3:
        if not parts:
            return None
        if len(parts) != 4 or parts[3] not in ("R", "T", "r", "t"):
            raise ValueError("expected '(SECONDS) CHANNEL ID#DATA'")
    stamp, channel, frame = parts[0], parts[1], parts[2]
    if stamp[0] != "(" or stamp[-1] != ")":
        raise ValueError(f"expected a timestamp in parentheses, got {stamp[:40]!r}")
    timestamp = float(stamp[1:-1])
    ident, sep, data = frame.partition("#")
    if not sep:
        raise ValueError(f"expected ID#DATA, got {frame[:40]!r}")
    size = len(ident)
    try:
        if (size != 3 and size != 8) or not ident.isalnum():  # int() would take "1_2" or "+12"
            raise ValueError
        can_id = int(ident, 16)
    except ValueError:
        raise ValueError(f"expected a CAN id of 3 or 8 hex digits, got {ident[:40]!r}") from None
    extended = size == 8
    if can_id & CAN_ERR_FLAG:
        payload = _hex(data, 8)
        return Frame(timestamp, can_id & CAN_ERR_MASK, True, payload, len(payload), channel, line,
                     is_error_frame=True)
    if extended and can_id > CAN_ERR_MASK:
        raise ValueError(f"a 29-bit id over 0x1FFFFFFF: {ident}")
    if not extended and can_id > 0x7FF:
        raise ValueError(f"an 11-bit id over 0x7FF: {ident}")
    if data[:1] == "#":  # CAN FD: flags nibble, then up to 64 bytes
        if data[1:2] == "#":
            raise ValueError("a CAN XL frame (not read)")
        if len(data) < 2 or data[1] not in _HEX:
            raise ValueError(f"expected a CAN FD flags digit after ##, got {data[:40]!r}")
        flags = int(data[1], 16)
        payload = _hex(data[2:], 64)
        if len(payload) not in FD_LENGTHS:
            raise ValueError(f"{len(payload)} data bytes: not a CAN FD length")
        return Frame(timestamp, can_id, extended, payload, len(payload), channel, line, is_fd=True,
                     bitrate_switch=bool(flags & CANFD_BRS), error_state_indicator=bool(flags & CANFD_ESI))
    data, _, len8 = data.partition("_")
    if len8 and (len(len8) != 1 or len8 not in _HEX or int(len8, 16) < 9):
        raise ValueError(f"expected a DLC 9..F after '_', got {len8[:40]!r}")
    if data[:1] in ("R", "r"):
        dlc = data[1:]
        if dlc and (len(dlc) != 1 or not dlc.isdigit() or int(dlc) > 8):
            raise ValueError(f"expected a remote frame's DLC 0..8, got {dlc[:40]!r}")
        return Frame(timestamp, can_id, extended, b"", int(dlc) if dlc else 0, channel, line,
                     is_remote_frame=True)
    payload = _hex(data, 8)
    if len8 and len(payload) != 8:
        raise ValueError(f"a DLC over 8 with {len(payload)} data bytes")
    return Frame(timestamp, can_id, extended, payload, len(payload), channel, line)


def _hex(data: str, most: int) -> bytes:
    if "." in data:  # cansend's byte separators
        data = data.replace(".", "")
    if len(data) > 2 * most:
        raise ValueError(f"more than {most} data bytes: {data[:40]!r}...")
    return bytes.fromhex(data)  # raises on anything but pairs of hex digits
