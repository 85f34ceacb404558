"""``--set COMPONENT.PARAM=VALUE``: change a loaded model's component
settings from the command line (the bus a robot's CAN is on today, the port
of a test broker) without editing the file."""

from __future__ import annotations

from dataclasses import replace
from types import MappingProxyType
from typing import Iterable

from ..errors import ModelError
from .fields import describe
from .loader import BITRATE, PORT
from .types import Model

#: the settings that may be changed this way, by component kind
SETTABLE = {"bus": ("interface", "channel", "bitrate"), "broker": ("host", "port")}
#: the settings that are numbers, checked as the model file's are
NUMERIC = {"bitrate": BITRATE, "port": PORT}


def apply_overrides(model: Model, items: Iterable[str]) -> Model:
    problems = []
    components = dict(model.components)
    for item in items:
        target, eq, value = item.partition("=")
        cid, dot, param = target.rpartition(".")
        if not eq or not dot:
            problems.append(f"--set {item}: expected COMPONENT.PARAM=VALUE, got {item!r}")
            continue
        comp = components.get(cid)
        if comp is None:
            problems.append(f"--set {item}: expected one of the known components "
                            f"({', '.join(sorted(c for c, v in components.items() if not v.implicit))}),"
                            f" got {cid!r}")
            continue
        allowed = SETTABLE.get(comp.kind.value, ())
        if param not in allowed:
            what = (f"one of {', '.join(allowed)} for {comp.kind.value} {cid}" if allowed else
                    "a bus's interface, channel or bitrate or a broker's host or port")
            problems.append(f"--set {item}: expected {what}, got {param!r}")
            continue
        converted: object = value
        check = NUMERIC.get(param)
        if check is not None:
            if not (value.isascii() and value.isdigit()):
                problems.append(f"--set {item}: expected an integer, got {value!r}")
                continue
            try:
                converted = check.convert(int(value) if len(value) < 20 else value)
            except ValueError:
                problems.append(f"--set {param}: expected {check.expected}, got {describe(value)}")
                continue
        components[cid] = replace(comp, params=MappingProxyType({**comp.params, param: converted}))
    if problems:
        raise ModelError(problems)
    return replace(model, components=MappingProxyType(components))
