"""YAML with positions: a composed node tree turned into plain values that
remember where they came from, so every model error can name
``FILE:LINE:COL``. Loading is safe (``yaml.SafeLoader`` constructors only).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterator

import yaml
import yaml.constructor


@dataclass(frozen=True)
class Mark:
    line: int  # 1-based
    col: int  # 1-based

    @classmethod
    def of(cls, node: yaml.Node) -> "Mark":
        return cls(node.start_mark.line + 1, node.start_mark.column + 1)


class LMap(dict):
    """A mapping that keeps the mark of itself, of each key and each value."""

    mark: Mark
    key_marks: dict[Any, Mark]
    value_marks: dict[Any, Mark]
    duplicate_keys: list[tuple[Any, Mark]]


class LList(list):
    mark: Mark
    item_marks: list[Mark]


class _Constructor(yaml.constructor.SafeConstructor):
    pass


def _scalar(constructor: _Constructor, node: yaml.ScalarNode) -> Any:
    return constructor.construct_object(node, deep=True)


_PLAIN = {"tag:yaml.org,2002:map", "tag:yaml.org,2002:seq"}


def _build(constructor: _Constructor, node: yaml.Node) -> Any:
    if isinstance(node, (yaml.MappingNode, yaml.SequenceNode)) and node.tag not in _PLAIN:
        raise yaml.constructor.ConstructorError(
            None, None, f"a tag this loader does not construct: {node.tag}", node.start_mark)
    if isinstance(node, yaml.MappingNode):
        constructor.flatten_mapping(node)
        out = LMap()
        out.mark = Mark.of(node)
        out.key_marks, out.value_marks, out.duplicate_keys = {}, {}, []
        for key_node, value_node in node.value:
            key = _build(constructor, key_node)
            if isinstance(key, (dict, list)):
                key = repr(key)
            if key in out:
                out.duplicate_keys.append((key, Mark.of(key_node)))
                continue  # the first definition stands
            out[key] = _build(constructor, value_node)
            out.key_marks[key] = Mark.of(key_node)
            out.value_marks[key] = Mark.of(value_node)
        return out
    if isinstance(node, yaml.SequenceNode):
        out_list = LList(_build(constructor, item) for item in node.value)
        out_list.mark = Mark.of(node)
        out_list.item_marks = [Mark.of(item) for item in node.value]
        return out_list
    return _scalar(constructor, node)


def load(text: str, name: str) -> tuple[Any, Mark]:
    """Parse one YAML document. Raises ``yaml.YAMLError`` (with its own
    marks) on a syntax error."""
    loader = yaml.SafeLoader(text)
    try:
        node = loader.get_single_node()
        if node is None:
            return None, Mark(1, 1)
        constructor = _Constructor()
        return _build(constructor, node), Mark.of(node)
    finally:
        loader.dispose()


def items(mapping: LMap) -> Iterator[tuple[Any, Any, Mark, Mark]]:
    for key, value in mapping.items():
        yield key, value, mapping.key_marks[key], mapping.value_marks[key]
