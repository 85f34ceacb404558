"""YAML with positions: a composed node tree turned into plain values that
remember where they came from, so every model error can name
``FILE:LINE:COL``. Loading is safe (``yaml.SafeLoader`` constructors only)
and bounded: the file's size, its nesting, its aliases and the number of
values they expand to are checked before any value is built, so a hostile
file costs at most a fraction of a second and a few MB.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Iterator

import yaml
import yaml.composer
import yaml.constructor
import yaml.resolver

try:
    from yaml._yaml import CParser  # libyaml's, where PyYAML was built with it
except ImportError:  # pragma: no cover - PyYAML without libyaml
    CParser = None

#: A model file larger than this is refused before it is read in full
#: (models/robot.yaml is 7 KB; a robot with a thousand observers about 100 KB).
MAX_BYTES = 512 * 1024
#: Mappings and lists inside each other, the document's own level included
#: (models/robot.yaml nests 6 deep).
MAX_DEPTH = 32
#: Alias uses (``*name``) in one file.
MAX_ALIASES = 1_000
#: Values (mappings, lists, scalars) the document holds, counted as they are
#: composed and again once every alias is expanded (models/robot.yaml: 655;
#: an observer takes about 14, so this is room for some 3,000 observers).
#: Composing takes about 5 us a value: a refusal is quick.
MAX_VALUES = 50_000
#: A number written with more characters than this is not read as a number
#: (no check accepts it; converting it can take quadratic time).
MAX_NUMBER_CHARS = 100


@dataclass(frozen=True)
class Mark:
    line: int  # 1-based
    col: int  # 1-based

    @classmethod
    def of(cls, node: yaml.Node | yaml.Event) -> "Mark":
        return cls(node.start_mark.line + 1, node.start_mark.column + 1)


class LoadProblem(Exception):
    """The document cannot be loaded within the bounds: where, what was
    expected and what was found (``FILE:LINE:COL: document: expected WHAT,
    got GOT``)."""

    def __init__(self, mark: Mark, expected: str, got: str) -> None:
        super().__init__(f"{mark.line}:{mark.col}: expected {expected}, got {got}")
        self.mark, self.expected, self.got = mark, expected, got


class LMap(dict):
    """A mapping that keeps the mark of itself, of each key and each value."""

    mark: Mark
    key_marks: dict[Any, Mark]
    value_marks: dict[Any, Mark]
    duplicate_keys: list[tuple[Any, Mark]]


class LList(list):
    mark: Mark
    item_marks: list[Mark]


def decode(data: bytes) -> str:
    """The text of a model file: UTF-8 (a byte order mark is allowed), no NUL.
    Raises :class:`LoadProblem` at the first byte that is not."""
    if data[:2] in (b"\xff\xfe", b"\xfe\xff"):
        raise LoadProblem(Mark(1, 1), "UTF-8 text", f"a UTF-16 byte order mark 0x{data[:2].hex().upper()}")
    try:
        text = data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise LoadProblem(_byte_mark(data, exc.start), "UTF-8 text",
                          f"byte 0x{data[exc.start]:02X}") from None
    nul = data.find(b"\0")
    if nul >= 0:
        raise LoadProblem(_byte_mark(data, nul), "UTF-8 text without NUL bytes",
                          "byte 0x00 (a UTF-16 file?)")
    return text


def _byte_mark(data: bytes, offset: int) -> Mark:
    line_start = data.rfind(b"\n", 0, offset) + 1
    col = len(data[line_start:offset].decode("utf-8", errors="replace")) + 1
    return Mark(data.count(b"\n", 0, offset) + 1, col)


class _Bounded:
    """A composer that counts nesting and aliases as it goes: past a bound
    it stops at once, before the rest of the file is parsed."""

    def __init__(self, text: str) -> None:
        super().__init__(text)  # type: ignore[call-arg]
        self.depth = self.aliases = self.values = 0

    def compose_node(self, parent: yaml.Node | None, index: Any) -> yaml.Node:
        if self.check_event(yaml.AliasEvent):
            self.aliases += 1
            if self.aliases > MAX_ALIASES:
                raise LoadProblem(Mark.of(self.peek_event()), f"at most {MAX_ALIASES} aliases",
                                  "more")
            return super().compose_node(parent, index)
        self.values += 1
        if self.values > MAX_VALUES:
            raise LoadProblem(Mark.of(self.peek_event()), f"at most {MAX_VALUES} values", "more")
        if self.check_event(yaml.MappingStartEvent, yaml.SequenceStartEvent):
            if self.depth >= MAX_DEPTH:
                raise LoadProblem(Mark.of(self.peek_event()),
                                  f"at most {MAX_DEPTH} levels of mappings and lists", "more")
            self.depth += 1
            try:
                return super().compose_node(parent, index)
            finally:
                self.depth -= 1
        return super().compose_node(parent, index)


class _Loader(_Bounded, yaml.SafeLoader):
    """PyYAML's own parser: the reference, and the one whose messages a
    broken file gets."""


if CParser is not None:
    class _FastLoader(_Bounded, CParser, yaml.composer.Composer, yaml.resolver.Resolver):
        """libyaml's parser (the same events, ten times as fast) under the
        same Python composer, so the same bounds and nodes."""

        def __init__(self, text: str) -> None:
            CParser.__init__(self, text)
            yaml.composer.Composer.__init__(self)
            yaml.resolver.Resolver.__init__(self)
            self.depth = self.aliases = self.values = 0

        get_single_node = yaml.composer.Composer.get_single_node
        compose_document = yaml.composer.Composer.compose_document


def compose(text: str, fast: bool = True) -> yaml.Node | None:
    """The document's node graph, bounded. With libyaml (``fast``) where it
    is installed; a file it refuses is parsed again by PyYAML, whose error
    (and verdict) counts."""
    if fast and CParser is not None:
        loader: Any = _FastLoader(text)
        try:
            return loader.get_single_node()
        except yaml.YAMLError:
            pass
        finally:
            loader.dispose()
    loader = _Loader(text)
    try:
        return loader.get_single_node()
    finally:
        loader.dispose()


def _measure(root: yaml.Node) -> None:
    """Checks what the composed graph expands to (aliases share nodes, so a
    few hundred bytes can stand for millions of values) without expanding
    it: the number of values and the depth of each node, computed once per
    node. Raises :class:`LoadProblem` on a bound or an alias to itself."""
    sizes: dict[int, tuple[int, int]] = {}  # id(node) -> (values, depth)
    open_nodes: set[int] = set()

    def visit(node: yaml.Node) -> tuple[int, int]:
        key = id(node)
        if key in sizes:
            return sizes[key]
        if key in open_nodes:
            raise LoadProblem(Mark.of(node), "no alias inside its own anchor's value",
                              "a recursive alias")
        if isinstance(node, yaml.ScalarNode):
            sizes[key] = (1, 0)
            return sizes[key]
        open_nodes.add(key)
        children = ([n for pair in node.value for n in pair] if isinstance(node, yaml.MappingNode)
                    else node.value)
        values, depth = 1, 1
        for child in children:
            child_values, child_depth = visit(child)
            values += child_values
            depth = max(depth, child_depth + 1)
            if values > MAX_VALUES:
                raise LoadProblem(Mark.of(node), f"at most {MAX_VALUES} values once aliases "
                                  "are expanded", "more")
            if depth > MAX_DEPTH:
                raise LoadProblem(Mark.of(node), f"at most {MAX_DEPTH} levels of mappings and "
                                  "lists once aliases are expanded", "more")
        open_nodes.discard(key)
        sizes[key] = (values, depth)
        return sizes[key]

    visit(root)


class _Constructor(yaml.constructor.SafeConstructor):
    pass


_NUMBERS = {"tag:yaml.org,2002:int", "tag:yaml.org,2002:float"}


def _scalar(constructor: _Constructor, node: yaml.ScalarNode) -> Any:
    if node.tag in _NUMBERS and len(node.value) > MAX_NUMBER_CHARS:
        return node.value  # kept as the text written: no check takes it for a number
    try:
        return constructor.construct_object(node, deep=True)
    except (ValueError, OverflowError, KeyError, IndexError):
        # a scalar that looks like a date or number but is none (2020-13-45,
        # !!int ""): the text written, which the field's own check judges
        return node.value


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
    marks) on a syntax error and :class:`LoadProblem` past a bound."""
    node = compose(text)
    if node is None:
        return None, Mark(1, 1)
    _measure(node)
    return _build(_Constructor(), node), Mark.of(node)


def items(mapping: LMap) -> Iterator[tuple[Any, Any, Mark, Mark]]:
    for key, value in mapping.items():
        yield key, value, mapping.key_marks[key], mapping.value_marks[key]
