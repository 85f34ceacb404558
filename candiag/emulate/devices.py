"""What the emulated devices do between SYNCs (their application).

A behaviour is called at each SYNC while the node is operational, before
its TPDOs are sampled (:data:`candiag.emulate.node.Behaviour`). They match
the objects of ``models/eds/drive.eds`` and ``models/eds/sonar.eds``.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING, Callable

if TYPE_CHECKING:
    from .node import Behaviour, EmulatedNode

TARGET_VELOCITY = 0x60FF
VELOCITY_ACTUAL = 0x606C
POSITION_ACTUAL = 0x6064
RANGES = 0x2000
RANGE_COUNT = 4


def _wrap_int32(value: int) -> int:
    return (value + 2**31) % 2**32 - 2**31


class DriveBehaviour:
    """A velocity-mode drive with an ideal controller: the actual velocity
    (0x606C) is the target velocity (0x60FF, from RPDO1) and the actual
    position (0x6064) integrates it (counts and counts per second)."""

    def __init__(self) -> None:
        self._last: float | None = None
        self._residue = 0.0

    def __call__(self, node: EmulatedNode, now: float) -> None:
        velocity = int(node.get_value(TARGET_VELOCITY))  # type: ignore[call-overload]
        if self._last is not None and now > self._last:
            travelled = velocity * (now - self._last) + self._residue
            steps = math.floor(travelled)
            self._residue = travelled - steps
            position = int(node.get_value(POSITION_ACTUAL))  # type: ignore[call-overload]
            node.set_value(POSITION_ACTUAL, 0, _wrap_int32(position + steps))
        self._last = now
        node.set_value(VELOCITY_ACTUAL, 0, velocity)


class SonarBehaviour:
    """Four range sensors (0x2000 sub 1..4, mm) looking at walls that drift
    slowly back and forth: a deterministic function of the time."""

    def __init__(self, base_mm: int = 1500, swing_mm: int = 500, period_s: float = 8.0) -> None:
        self.base_mm = base_mm
        self.swing_mm = swing_mm
        self.period_s = period_s

    def __call__(self, node: EmulatedNode, now: float) -> None:
        for sensor in range(1, RANGE_COUNT + 1):
            phase = 2 * math.pi * (now / self.period_s + sensor / RANGE_COUNT)
            value = self.base_mm + self.swing_mm * math.sin(phase)
            node.set_value(RANGES, sensor, max(0, min(0xFFFF, round(value))))


#: Behaviours by the name a node spec gives (``NodeSpec.behaviour``).
BEHAVIOURS: dict[str, Callable[[], "Behaviour"]] = {
    "drive": DriveBehaviour,
    "sonar": SonarBehaviour,
}
