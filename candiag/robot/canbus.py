"""The CAN service: the robot's CANopen master on the bus (python-can).

It opens the bus named by ``CANDIAG_CAN_INTERFACE`` / ``CANDIAG_CAN_CHANNEL``
(default ``virtual`` / ``robot``; python-can's ``virtual`` joins buses in one
process only, so several processes share a bus over ``udp_multicast``, inside
a private network namespace, or over ``socketcan`` on ``vcan0``/``can0``).

- ``sync`` sends SYNC (COB-ID 0x080, DLC 0) every 20 ms;
- NMT start to all nodes (0x000: ``01 00``) at start-up and whenever a node
  boots (heartbeat COB-ID 0x700+id with state 0x00);
- ``reader`` takes the drive's TPDO1 (0x182: position, velocity, int32 LE)
  and the sonar's TPDO1 (0x183: four uint16 ranges, mm);
- CAN_2 (``robot/call/can/drive``): the request's ``velocity`` goes out at
  once as the drive's RPDO1 (0x202: target velocity, int32 LE); the answer
  is the latest odometry, only if it is fresher than :data:`FRESH_S`;
- CAN_1 (``robot/call/can/sonar``): the latest ranges, likewise.

A silent node therefore makes its call go unanswered: CAN_2's input in the
model is ``drive.tpdo1``. ``silent`` also takes the frame outputs ``SYNC``
and ``drive.rpdo1``.
"""

from __future__ import annotations

import logging
import os
import struct
import threading

from . import CALL_CAN_DRIVE, CALL_CAN_SONAR
from .base import Json, RobotService, ServiceError

logger = logging.getLogger(__name__)

ENV_CAN_INTERFACE = "CANDIAG_CAN_INTERFACE"
ENV_CAN_CHANNEL = "CANDIAG_CAN_CHANNEL"
DEFAULT_INTERFACE = "virtual"
DEFAULT_CHANNEL = "robot"

DRIVE_NODE_ID = 2
SONAR_NODE_ID = 3
SYNC_COB_ID = 0x080
NMT_COB_ID = 0x000
NMT_START = 0x01
HEARTBEAT_BASE = 0x700
DRIVE_TPDO1 = 0x180 + DRIVE_NODE_ID
SONAR_TPDO1 = 0x180 + SONAR_NODE_ID
DRIVE_RPDO1 = 0x200 + DRIVE_NODE_ID

SYNC_PERIOD_S = 0.02
#: Answers carry only data younger than this.
FRESH_S = 0.1
READ_TIMEOUT_S = 0.05
ERROR_LOG_S = 5.0

SYNC_KEY = "frame/SYNC"
RPDO_KEY = "frame/drive.rpdo1"


class CanService(RobotService):
    name = "CAN"
    outputs = {"CAN_1": CALL_CAN_SONAR, "CAN_2": CALL_CAN_DRIVE,
               "SYNC": SYNC_KEY, "drive.rpdo1": RPDO_KEY}

    def setup(self) -> None:
        import can  # here: no other service pays for python-can

        self._can = can
        interface = os.environ.get(ENV_CAN_INTERFACE) or DEFAULT_INTERFACE
        channel = os.environ.get(ENV_CAN_CHANNEL) or DEFAULT_CHANNEL
        try:
            self.bus = can.Bus(interface=interface, channel=channel)
        except (can.CanError, ImportError, OSError, ValueError) as exc:
            raise ServiceError(f"cannot open the bus: interface={interface} channel={channel}:"
                               f" {exc}") from exc
        self.bus_name = f"{interface}:{channel}"
        self._bus_lock = threading.Lock()
        self._send_failing = False
        self._last_read_error = -ERROR_LOG_S
        self.drive: tuple[int, int] | None = None
        self.drive_at: float | None = None
        self.ranges: tuple[int, ...] | None = None
        self.sonar_at: float | None = None
        self.worker("sync", SYNC_PERIOD_S, self._sync)
        self.worker("reader", 0, self._read)
        self.serve(CALL_CAN_DRIVE, self._drive)
        self.serve(CALL_CAN_SONAR, self._sonar)
        self._nmt_start("start-up")

    def close(self) -> None:
        self.bus.shutdown()

    # -- frames -------------------------------------------------------------
    def _send_frame(self, cob_id: int, data: bytes) -> None:
        msg = self._can.Message(arbitration_id=cob_id, data=data, is_extended_id=False)
        try:
            with self._bus_lock:
                self.bus.send(msg)
        except self._can.CanError as exc:
            if not self._send_failing:
                logger.warning("send failed: bus=%s cob_id=0x%03X error=%s", self.bus_name,
                               cob_id, exc)
            self._send_failing = True
            return
        if self._send_failing:
            logger.info("send recovered: bus=%s", self.bus_name)
            self._send_failing = False

    def _nmt_start(self, why: str) -> None:
        logger.info("nmt start: bus=%s nodes=all reason=%s", self.bus_name, why)
        self._send_frame(NMT_COB_ID, bytes([NMT_START, 0]))

    def _sync(self) -> None:
        if SYNC_KEY not in self.faults.silent:
            self._send_frame(SYNC_COB_ID, b"")

    def _read(self) -> None:
        try:
            msg = self.bus.recv(READ_TIMEOUT_S)
        except self._can.CanError as exc:
            now = self.clock()
            if now - self._last_read_error >= ERROR_LOG_S:
                logger.warning("receive failed: bus=%s error=%s", self.bus_name, exc)
                self._last_read_error = now
            self.wait(0.1)
            return
        if msg is None or msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return
        cob_id, data = msg.arbitration_id, bytes(msg.data)
        booted = None
        with self.lock:
            now = self.clock()
            if cob_id == DRIVE_TPDO1 and len(data) >= 8:
                self.drive = struct.unpack_from("<ii", data)
                self.drive_at = now
            elif cob_id == SONAR_TPDO1 and len(data) >= 8:
                self.ranges = struct.unpack_from("<4H", data)
                self.sonar_at = now
            elif HEARTBEAT_BASE < cob_id <= HEARTBEAT_BASE + 127 and data[:1] == b"\x00":
                booted = cob_id - HEARTBEAT_BASE
        if booted is not None:
            logger.info("boot-up seen: bus=%s node_id=%d", self.bus_name, booted)
            self._nmt_start(f"boot-up of node {booted}")

    # -- calls --------------------------------------------------------------
    def _drive(self, request: Json) -> Json | None:
        velocity = max(-2**31, min(2**31 - 1, int(request.get("velocity", 0))))
        if RPDO_KEY not in self.faults.silent:
            self._send_frame(DRIVE_RPDO1, struct.pack("<i", velocity))
        now = self.clock()
        if self.drive is None or self.drive_at is None or now - self.drive_at >= FRESH_S:
            return None
        position, actual = self.drive
        return {"position": position, "velocity": actual,
                "age_ms": round((now - self.drive_at) * 1000)}

    def _sonar(self, _request: Json) -> Json | None:
        now = self.clock()
        if self.ranges is None or self.sonar_at is None or now - self.sonar_at >= FRESH_S:
            return None
        return {"ranges": list(self.ranges), "age_ms": round((now - self.sonar_at) * 1000)}
