"""Several emulated nodes on one python-can Bus.

:class:`EmulatedNetwork` owns one reader thread on the Bus (every frame
goes to every node; each picks its own) and the nodes' timer threads. It
does not own the Bus: the caller opens it before and shuts it down after
:meth:`EmulatedNetwork.stop`.
"""

from __future__ import annotations

import logging
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Iterable, Iterator

import can

from .devices import BEHAVIOURS
from .node import EmulatedNode
from .timers import Clock

logger = logging.getLogger(__name__)


@dataclass(frozen=True)
class NodeSpec:
    """One emulated node: its name (for logs), node id, EDS file, stored
    heartbeat period (None: the EDS default of 0x1017) and behaviour (a
    name in :data:`candiag.emulate.devices.BEHAVIOURS`, or None)."""

    name: str
    node_id: int
    eds: str | Path
    heartbeat_ms: int | None = None
    behaviour: str | None = None


class EmulatedNetwork:
    """Emulated nodes sharing ``bus``. ``poll_s`` bounds how long
    :meth:`stop` waits for the reader to notice."""

    poll_s: float = 0.05

    def __init__(self, bus: can.BusABC, specs: Iterable[NodeSpec], *, clock: Clock = time.monotonic) -> None:
        self.bus = bus
        self._send_lock = threading.Lock()
        self._send_failing = False
        self._reader: threading.Thread | None = None
        self._stopping = threading.Event()
        self.nodes: dict[str, EmulatedNode] = {}
        ids: dict[int, str] = {}
        for spec in specs:
            if spec.name in self.nodes:
                raise ValueError(f"two emulated nodes named {spec.name!r}")
            if spec.node_id in ids:
                raise ValueError(f"node id {spec.node_id} given to {ids[spec.node_id]!r} and {spec.name!r}")
            if spec.behaviour is not None and spec.behaviour not in BEHAVIOURS:
                known = ", ".join(sorted(BEHAVIOURS))
                raise ValueError(f"unknown behaviour {spec.behaviour!r} for {spec.name!r} (known: {known})")
            behaviour = BEHAVIOURS[spec.behaviour]() if spec.behaviour else None
            ids[spec.node_id] = spec.name
            self.nodes[spec.name] = EmulatedNode(
                spec.name, spec.node_id, spec.eds, self,
                heartbeat_ms=spec.heartbeat_ms, clock=clock, behaviour=behaviour,
            )

    def __getitem__(self, name: str) -> EmulatedNode:
        return self.nodes[name]

    def __iter__(self) -> Iterator[EmulatedNode]:
        return iter(self.nodes.values())

    # -- life cycle -----------------------------------------------------------------
    def start(self) -> None:
        """Start the reader, then power every node on (in the given order)."""
        if self._reader is not None:
            return
        self._stopping.clear()
        self._reader = threading.Thread(
            target=self._read_loop, name=f"emulate-reader-{self.bus.channel_info}", daemon=True
        )
        self._reader.start()
        for node in self.nodes.values():
            node.start()

    def stop(self) -> None:
        """Stop the reader, power every node off, and join every thread
        started (the Bus stays open)."""
        reader, self._reader = self._reader, None
        if reader is not None:
            self._stopping.set()
            reader.join(self.poll_s * 20 + 1.0)
            if reader.is_alive():
                logger.error("reader did not stop: bus=%s", self.bus.channel_info)
        for node in self.nodes.values():
            node.stop()

    def __enter__(self) -> "EmulatedNetwork":
        self.start()
        return self

    def __exit__(
        self, exc_type: type[BaseException] | None, exc: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.stop()

    # -- the FramePort of the nodes ---------------------------------------------------------
    def send(self, cob_id: int, data: bytes) -> None:
        msg = can.Message(arbitration_id=cob_id, data=data, is_extended_id=cob_id > 0x7FF)
        try:
            with self._send_lock:
                self.bus.send(msg)
        except can.CanError as exc:
            if not self._send_failing:
                logger.warning("send failed: bus=%s cob_id=0x%03X error=%s", self.bus.channel_info, cob_id, exc)
            self._send_failing = True
            return
        if self._send_failing:
            logger.info("send recovered: bus=%s", self.bus.channel_info)
            self._send_failing = False

    # -- the reader ------------------------------------------------------------------------------
    def _read_loop(self) -> None:
        while not self._stopping.is_set():
            try:
                msg = self.bus.recv(self.poll_s)
            except can.CanError as exc:
                if self._stopping.is_set():
                    return
                # a device keeps listening: an interface that went down (ENETDOWN)
                # comes back, so wait and read again instead of going deaf for good
                logger.warning("reader error: bus=%s error=%s", self.bus.channel_info, exc)
                self._stopping.wait(max(self.poll_s, 0.05))
                continue
            if msg is None or msg.is_error_frame or msg.is_extended_id:
                continue
            data = bytes(msg.data)
            for node in self.nodes.values():
                try:
                    if msg.is_remote_frame:
                        node.on_remote(msg.arbitration_id)  # a node guard request
                    else:
                        node.on_frame(msg.arbitration_id, data)
                except Exception:
                    logger.exception("frame handling failed: node=%s cob_id=0x%03X", node.name, msg.arbitration_id)


def run_nodes(specs: Iterable[NodeSpec], bus: can.BusABC, *, clock: Clock = time.monotonic) -> EmulatedNetwork:
    """Build the nodes of ``specs`` on ``bus`` and start them; the caller
    stops the returned network (and then shuts the bus down)."""
    network = EmulatedNetwork(bus, specs, clock=clock)
    network.start()
    return network
