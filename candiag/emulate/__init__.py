"""Emulated CANopen devices, so tests and the demo run without hardware.

Each node is a CiA 301 device built on canopen's LocalNode from an EDS file
(``models/eds/drive.eds``, ``models/eds/sonar.eds``): boot-up and
pre-operational on power-on, NMT commands (addressed and broadcast, resets
included) handled by the emulator, heartbeat per 0x1017, SDO in
pre-operational and operational, TPDOs on SYNC or by event timer and RPDOs
in operational only, EMCY, and reversible fault switches.

Running nodes on a bus (what ``candiag emulate`` calls)::

    run_nodes(specs: Iterable[NodeSpec], bus: can.BusABC, *,
              clock: Callable[[], float] = time.monotonic) -> EmulatedNetwork

    NodeSpec(name: str, node_id: int, eds: str | Path,
             heartbeat_ms: int | None = None,   # None: the EDS default
             behaviour: str | None = None)      # "drive", "sonar" or None

``run_nodes`` starts the nodes (each sends its boot-up at once); stop them
with ``network.stop()``, which joins every thread they made, then shut the
Bus down yourself (the network does not own it). ``network["drive"]`` is an
:class:`EmulatedNode`; its ``faults`` (:class:`Faults`) and its methods
``raise_emcy``, ``clear_emcy``, ``fall_to`` and ``power_cycle`` inject faults.

Example::

    bus = can.Bus(interface="virtual", channel="robot")
    network = run_nodes([NodeSpec("drive", 2, "models/eds/drive.eds", 100, "drive")], bus)
    network["drive"].faults.stop_heartbeat()
    ...
    network.stop(); bus.shutdown()
"""

from .devices import BEHAVIOURS, DriveBehaviour, SonarBehaviour
from .faults import Babble, Faults
from .network import EmulatedNetwork, NodeSpec, run_nodes
from .nmt import NMTCommand, Service
from .node import EmulatedNode, FramePort

__all__ = [
    "BEHAVIOURS", "Babble", "DriveBehaviour", "EmulatedNetwork", "EmulatedNode", "Faults",
    "FramePort", "NMTCommand", "NodeSpec", "Service", "SonarBehaviour", "run_nodes",
]
