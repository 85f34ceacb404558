"""The paper's fault scenarios (section 4) and ours, as offline cases.

Each scenario names failing components with a failure mode (or observers
violated directly, e.g. an EMCY) and what the paper or DESIGN.md expects:
the diagnosis and the restart set. For a model without a scenario list,
every component crashing alone is a scenario.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from .model.types import Model
from .simulate import FailureMode, observations


@dataclass(frozen=True)
class Scenario:
    name: str
    description: str
    faults: dict[str, FailureMode] = field(default_factory=dict)
    violated: tuple[str, ...] = ()  # extra observers violated directly
    expected: tuple[str, ...] | None = None
    expected_restart: tuple[str, ...] | None = None

    def observations(self, model: Model) -> dict[str, str]:
        obs = observations(model, self.faults)
        obs.update({o: "violated" for o in self.violated})
        return obs


def _s(name, description, faults=None, violated=(), expected=None, restart=None) -> Scenario:
    return Scenario(name, description, {c: FailureMode(m) for c, m in (faults or {}).items()},
                    tuple(violated), tuple(expected) if expected else None,
                    tuple(sorted(restart)) if restart else None)


#: The robot of models/robot.yaml: the paper's experiments first.
ROBOT = (
    _s("kill-worldmodel", "killed WorldModel (paper: WM restarted alone)",
       {"WorldModel": "crash"}, expected=["WorldModel"], restart=["WorldModel"]),
    _s("deadlock-motion", "deadlocked Motion (paper, Fig. 3: BE and MO restarted)",
       {"Motion": "hang"}, expected=["Motion"], restart=["BehaviorEngine", "Motion"]),
    _s("kill-laser", "killed Laser (paper: BE, GoalLocator and Laser restarted)",
       {"Laser": "crash"}, expected=["Laser"], restart=["BehaviorEngine", "GoalLocator", "Laser"]),
    _s("deadlock-can", "deadlocked CAN service (paper, Fig. 4: MO and SO go silent)",
       {"CAN": "hang"}, expected=["CAN"], restart=["BehaviorEngine", "CAN", "Motion", "Sonar"]),
    _s("silent-drive", "drive node goes silent", {"drive": "silent"},
       expected=["drive"], restart=["drive"]),
    _s("preop-sonar", "sonar node drops to pre-operational (heartbeat state, no PDOs)",
       {"sonar": "silent"}, expected=["sonar"], restart=["sonar"]),
    _s("emcy-drive", "drive raises an EMCY", violated=["drive_emcy"],
       expected=["drive"], restart=["drive"]),
    _s("dead-bus", "CAN bus can0 fails (every frame on it stops)", {"can0": "crash"},
       expected=["can0"], restart=["can0"]),
    _s("broker-down", "MQTT broker stops", {"mqtt": "crash"}, expected=["mqtt"], restart=["mqtt"]),
)


def scenarios_for(model: Model) -> tuple[Scenario, ...]:
    if model.name == "robot":
        return ROBOT
    return tuple(_s(f"crash-{cid}", f"{cid} crashes", {cid: "crash"}, expected=[cid])
                 for cid in model.components)
