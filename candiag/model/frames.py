"""The CAN id rules of a model's frame connections: one connection per id
on a bus, and on a bus with CANopen nodes the ids of CiA 301's predefined
connection set used as the protocol uses them (docs/model.md, Connections)."""

from __future__ import annotations

from typing import Mapping

from . import canopen_ids
from .fields import Problems
from .located import Mark
from .types import Component, Connection, Kind


def check_cob_ids(p: Problems, components: Mapping[str, Component],
                  connections: Mapping[str, Connection], marks: Mapping[str, Mark],
                  implicit: set[str]) -> None:
    """Reports every frame connection that shares its CAN id with another
    on its bus or misuses a CANopen id. ``implicit`` are the connections
    the loader made itself (``NODE.heartbeat``): they hold their ids, and
    are not reported themselves."""
    node_ids: dict[str, dict[int, str]] = {}  # bus -> node_id -> node
    for comp in components.values():
        if comp.kind is Kind.CANOPEN_NODE and comp.params["node_id"] is not None:
            node_ids.setdefault(comp.params["bus"], {}).setdefault(comp.params["node_id"], comp.id)
    holders: dict[tuple, str] = {}
    for conn in connections.values():
        if conn.cob_id is None or conn.type.value != "frame":
            continue
        path = f"connections.{conn.id}.cob_id"
        first = holders.setdefault((conn.via, conn.extended, conn.cob_id, conn.mask), conn.id)
        if conn.id in implicit:
            continue  # two nodes with one node_id: the node_id's own problem
        if not conn.extended and conn.via in node_ids \
                and _misused(p, components, conn, node_ids[conn.via], marks[conn.id], path):
            continue  # that says it; the same id twice would be a second line for one mistake
        if first != conn.id:
            p.add_text(marks[conn.id], path, f"a CAN id no other frame on bus {conn.via} has",
                       f"0x{conn.cob_id:03X}, already {first} (line {marks[first].line})")


def _misused(p: Problems, components: Mapping[str, Component], conn: Connection,
             nodes: dict[int, str], mark: Mark, path: str) -> bool:
    """Reports a CANopen id used as the protocol does not; True if it did."""
    problem = _misuse(components, conn, nodes)
    if problem is not None:
        p.add_text(mark, path, *problem)
    return problem is not None


def _misuse(components: Mapping[str, Component], conn: Connection,
            nodes: dict[int, str]) -> tuple[str, str] | None:
    cob, producer = conn.cob_id, conn.producer
    kind = components[producer].kind
    if cob == canopen_ids.NMT:
        if kind is not Kind.SERVICE:
            return "NMT commands (0x000) from a master, not a node", f"0x000 from {producer}"
        return None
    if cob == canopen_ids.SYNC:
        if kind is Kind.CAN_NODE:
            return ("SYNC (0x080) from a master or a CANopen node, not a plain CAN node",
                    f"0x080 from {producer}")
        return None
    split = canopen_ids.split(cob)
    if split is None:
        return None
    obj, node_id = split
    what = f"0x{cob:03X} is the {obj.upper()} of node_id {node_id}"
    node = nodes.get(node_id)
    if node is None:
        if obj in ("emcy", "heartbeat"):
            return (f"the {obj.upper()} of a node of the model ({what}, and no node on bus "
                    f"{conn.via} has that node_id)", f"one from {producer}")
        return None
    if obj in canopen_ids.TRANSMIT:
        if producer != node:
            return f"a frame produced by {node} ({what})", f"one from {producer}"
    elif producer == node:
        return (f"a COB-ID that {node} transmits (0x{cob:03X} is its own {obj.upper()})",
                f"0x{cob:03X} from {node}")
    elif kind is Kind.CANOPEN_NODE:
        return f"a frame for {node} from a master, not from another node ({what})", f"one from {producer}"
    return None
